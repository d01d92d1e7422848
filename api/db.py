"""SQLite connections for the service's own tables (artefact metadata, jobs).

One file, opened once per thread (a sqlite3 connection must not cross threads), in WAL mode
so readers (the API polling a job) never block the writer (a worker's heartbeat), with a busy
timeout so concurrent writers from several worker processes wait instead of failing.
"""
from __future__ import annotations

import sqlite3
import threading
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator


class Database:
    """A SQLite file shared by threads and processes.

    Parameters
    ----------
    path : Path
        The database file; its directory is created.
    journal : {"wal", "delete"}
        WAL needs shared memory, so one host; "delete" for a network file system.
    busy_timeout_s : float
        How long a write waits for another process's write lock.
    """

    def __init__(self, path: Path, journal: str = "wal", busy_timeout_s: float = 30.0) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.journal = journal
        self.busy_timeout_s = busy_timeout_s
        self._local = threading.local()

    def connection(self) -> sqlite3.Connection:
        conn = getattr(self._local, "conn", None)
        if conn is None:
            # isolation_level=None: we issue BEGIN IMMEDIATE ourselves, so a read-modify-write
            # takes the write lock before it reads and two workers cannot claim one job.
            conn = sqlite3.connect(self.path, timeout=self.busy_timeout_s, isolation_level=None)
            conn.row_factory = sqlite3.Row
            conn.execute(f"PRAGMA journal_mode={self.journal}")
            conn.execute("PRAGMA synchronous=NORMAL" if self.journal == "wal" else "PRAGMA synchronous=FULL")
            conn.execute("PRAGMA foreign_keys=ON")
            self._local.conn = conn
        return conn

    @contextmanager
    def write(self) -> Iterator[sqlite3.Connection]:
        """A transaction holding the write lock from its first statement."""
        conn = self.connection()
        conn.execute("BEGIN IMMEDIATE")
        try:
            yield conn
        except BaseException:
            conn.execute("ROLLBACK")
            raise
        conn.execute("COMMIT")

    def read(self, sql: str, args: tuple = ()) -> list[sqlite3.Row]:
        return self.connection().execute(sql, args).fetchall()
