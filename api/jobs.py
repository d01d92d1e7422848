"""The job table: every job's life, kept by us in SQLite so nothing depends on the queue.

States::

    queued ──claim──► running ──finish──► succeeded
       ▲                 │  └───fail────► failed ──retry──► queued
       └──(worker died, attempts left)──┘  cancel (queued/running) ──► cancelled ──retry──► queued

A worker *claims* a queued job in one conditional update, which gives it a lease (worker id +
attempt number); every later write of that run (heartbeat, progress, finish, fail) is
conditional on the lease still being current. So a job delivered twice by the queue is run
once, a worker presumed dead that comes back cannot overwrite its successor's result, and a
cancelled job's late result is dropped: no job completes twice.

`sweep` finds running jobs whose worker died: on this host by its pid, anywhere by a
heartbeat older than the staleness bound. Each goes back to queued while attempts remain,
else to failed with the reason. The caller re-enqueues what `sweep` returns.
"""
from __future__ import annotations

import json
import os
import socket
import time
import uuid
from dataclasses import dataclass
from pathlib import Path

from api.db import Database
from api.errors import Conflict, NotFound

STATES = ("queued", "running", "succeeded", "failed", "cancelled")
TERMINAL = ("succeeded", "failed", "cancelled")

_SCHEMA = """
CREATE TABLE IF NOT EXISTS jobs (
    id TEXT PRIMARY KEY,
    kind TEXT NOT NULL,
    state TEXT NOT NULL,
    params TEXT NOT NULL,
    owner TEXT NOT NULL,
    progress REAL NOT NULL DEFAULT 0,
    message TEXT NOT NULL DEFAULT '',
    result TEXT,
    error TEXT,
    attempts INTEGER NOT NULL DEFAULT 0,
    max_attempts INTEGER NOT NULL,
    created REAL NOT NULL,
    queued_at REAL NOT NULL,
    started REAL,
    finished REAL,
    updated REAL NOT NULL,
    worker TEXT,
    host TEXT,
    pid INTEGER,
    heartbeat REAL,
    history TEXT NOT NULL DEFAULT '[]'
);
CREATE INDEX IF NOT EXISTS jobs_state ON jobs(state, created);
CREATE INDEX IF NOT EXISTS jobs_kind ON jobs(kind, created);
"""


@dataclass(frozen=True)
class Job:
    """One row of the job table (times are Unix seconds)."""

    id: str
    kind: str
    state: str
    params: dict
    owner: str
    progress: float
    message: str
    result: str | None
    error: str | None
    attempts: int
    max_attempts: int
    created: float
    queued_at: float
    started: float | None
    finished: float | None
    updated: float
    worker: str | None
    host: str | None
    pid: int | None
    heartbeat: float | None
    history: list[dict]


@dataclass(frozen=True)
class Lease:
    """The right to write one run of a job."""

    job_id: str
    worker: str
    attempt: int


class LeaseLost(Exception):
    """The run no longer owns its job (cancelled, or taken over after a presumed death)."""


def pid_alive(pid: int) -> bool:
    """Whether process `pid` on this host exists and is not a zombie."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return True
    return stat.rsplit(")", 1)[-1].split()[0] != "Z"


def _row(r) -> Job:
    d = dict(r)
    d["params"] = json.loads(d["params"])
    d["history"] = json.loads(d["history"])
    return Job(**d)


class JobTable:
    """Jobs in the SQLite file of `db`."""

    def __init__(self, db: Database) -> None:
        self.db = db
        self.db.connection().executescript(_SCHEMA)

    # -- reading ------------------------------------------------------------------------------
    def get(self, job_id: str) -> Job:
        rows = self.db.read("SELECT * FROM jobs WHERE id = ?", (job_id,))
        if not rows:
            raise NotFound("job", job_id, "path.job_id")
        return _row(rows[0])

    def list(self, kind: str | None = None, state: str | None = None, limit: int = 50,
             offset: int = 0) -> tuple[list[Job], int]:
        clauses, args = [], []
        if kind:
            clauses.append("kind = ?")
            args.append(kind)
        if state:
            clauses.append("state = ?")
            args.append(state)
        where = f"WHERE {' AND '.join(clauses)}" if clauses else ""
        total = self.db.read(f"SELECT COUNT(*) FROM jobs {where}", tuple(args))[0][0]
        rows = self.db.read(f"SELECT * FROM jobs {where} ORDER BY created, id LIMIT ? OFFSET ?",
                            (*args, limit, offset))
        return [_row(r) for r in rows], total

    def queued_before(self, t: float) -> list[str]:
        return [r["id"] for r in self.db.read(
            "SELECT id FROM jobs WHERE state = 'queued' AND queued_at < ? ORDER BY created", (t,))]

    # -- life cycle ---------------------------------------------------------------------------
    def submit(self, kind: str, params: dict, owner: str, max_attempts: int) -> Job:
        now = time.time()
        job_id = uuid.uuid4().hex
        with self.db.write() as conn:
            conn.execute(
                "INSERT INTO jobs (id, kind, state, params, owner, max_attempts, created, queued_at,"
                " updated, history) VALUES (?, ?, 'queued', ?, ?, ?, ?, ?, ?, ?)",
                (job_id, kind, json.dumps(params), owner, max_attempts, now, now, now,
                 json.dumps([{"t": now, "event": "submitted", "by": owner}])))
        return self.get(job_id)

    def _append(self, conn, job_id: str, event: dict) -> None:
        (hist,) = conn.execute("SELECT history FROM jobs WHERE id = ?", (job_id,)).fetchone()
        h = json.loads(hist)
        h.append(event)
        conn.execute("UPDATE jobs SET history = ? WHERE id = ?", (json.dumps(h[-50:]), job_id))

    def claim(self, job_id: str, worker: str, pid: int | None = None,
              host: str | None = None) -> Lease | None:
        """Start a run of a queued job; None when it is not queued (taken, done, cancelled)."""
        now = time.time()
        pid = os.getpid() if pid is None else pid
        host = socket.gethostname() if host is None else host
        with self.db.write() as conn:
            cur = conn.execute(
                "UPDATE jobs SET state = 'running', attempts = attempts + 1, worker = ?, host = ?,"
                " pid = ?, heartbeat = ?, started = ?, updated = ?, progress = 0, message = '',"
                " error = NULL WHERE id = ? AND state = 'queued'",
                (worker, host, pid, now, now, now, job_id))
            if cur.rowcount != 1:
                return None
            (attempt,) = conn.execute("SELECT attempts FROM jobs WHERE id = ?", (job_id,)).fetchone()
            self._append(conn, job_id, {"t": now, "event": "started", "worker": worker,
                                        "host": host, "pid": pid, "attempt": attempt})
        return Lease(job_id, worker, attempt)

    def _leased(self, conn, lease: Lease, sets: str, args: tuple) -> None:
        cur = conn.execute(
            f"UPDATE jobs SET {sets} WHERE id = ? AND state = 'running' AND worker = ? AND attempts = ?",
            (*args, lease.job_id, lease.worker, lease.attempt))
        if cur.rowcount != 1:
            raise LeaseLost(f"job {lease.job_id}: attempt {lease.attempt} on {lease.worker} no longer owns it")

    def heartbeat(self, lease: Lease, progress: float | None = None, message: str | None = None) -> None:
        """Prove the run is alive, optionally with progress in [0, 1]; `LeaseLost` if it is not ours."""
        now = time.time()
        with self.db.write() as conn:
            if progress is None:
                self._leased(conn, lease, "heartbeat = ?, updated = updated", (now,))
            else:
                self._leased(conn, lease, "heartbeat = ?, updated = ?, progress = ?, message = ?",
                             (now, now, min(max(float(progress), 0.0), 1.0), message or ""))

    def finish(self, lease: Lease, result: str) -> None:
        now = time.time()
        with self.db.write() as conn:
            self._leased(conn, lease, "state = 'succeeded', result = ?, progress = 1, finished = ?,"
                         " updated = ?, message = 'done'", (result, now, now))
            self._append(conn, lease.job_id, {"t": now, "event": "succeeded", "attempt": lease.attempt})

    def fail(self, lease: Lease, error: str) -> None:
        now = time.time()
        with self.db.write() as conn:
            self._leased(conn, lease, "state = 'failed', error = ?, finished = ?, updated = ?",
                         (error, now, now))
            self._append(conn, lease.job_id, {"t": now, "event": "failed", "attempt": lease.attempt,
                                              "error": error})

    def cancel(self, job_id: str, by: str) -> Job:
        """Cancel a queued or running job (a running one stops at its next progress report)."""
        now = time.time()
        with self.db.write() as conn:
            cur = conn.execute("UPDATE jobs SET state = 'cancelled', finished = ?, updated = ?"
                               " WHERE id = ? AND state IN ('queued', 'running')", (now, now, job_id))
            if cur.rowcount == 1:
                self._append(conn, job_id, {"t": now, "event": "cancelled", "by": by})
        if cur.rowcount != 1:
            job = self.get(job_id)
            raise Conflict("job_finished", f"job {job_id} is {job.state}; only a queued or running "
                           "job can be cancelled", "path.job_id")
        return self.get(job_id)

    def retry(self, job_id: str, by: str) -> Job:
        """Queue a failed or cancelled job again, with a fresh attempt budget."""
        now = time.time()
        with self.db.write() as conn:
            cur = conn.execute(
                "UPDATE jobs SET state = 'queued', attempts = 0, error = NULL, result = NULL,"
                " progress = 0, message = '', finished = NULL, worker = NULL, pid = NULL, host = NULL,"
                " heartbeat = NULL, queued_at = ?, updated = ? WHERE id = ? AND state IN ('failed', 'cancelled')",
                (now, now, job_id))
            if cur.rowcount == 1:
                self._append(conn, job_id, {"t": now, "event": "retried", "by": by})
        if cur.rowcount != 1:
            job = self.get(job_id)
            raise Conflict("job_not_retryable", f"job {job_id} is {job.state}; only a failed or "
                           "cancelled job can be retried", "path.job_id")
        return self.get(job_id)

    # -- supervision --------------------------------------------------------------------------
    def sweep(self, stale_after_s: float, host: str | None = None,
              timeout_s: float | None = None) -> list[str]:
        """Recover running jobs whose worker is gone; return the ids put back in the queue.

        A worker is gone when its heartbeat is older than `stale_after_s`, or, for a worker on
        this host, when its process no longer exists. A job running longer than `timeout_s`
        fails (not re-queued: a run that hangs would hang again); its worker's late result is
        dropped by the lease."""
        now = time.time()
        host = socket.gethostname() if host is None else host
        rows = self.db.read("SELECT id, worker, host, pid, heartbeat, started, attempts, max_attempts"
                            " FROM jobs WHERE state = 'running'")
        requeued = []
        for r in rows:
            if timeout_s is not None and now - (r["started"] or now) > timeout_s:
                with self.db.write() as conn:
                    why = (f"ran longer than the job timeout of {timeout_s:g} s on worker {r['worker']} "
                           f"(attempt {r['attempts']} of {r['max_attempts']})")
                    cur = conn.execute(
                        "UPDATE jobs SET state = 'failed', error = ?, finished = ?, updated = ?"
                        " WHERE id = ? AND state = 'running' AND worker = ? AND attempts = ?",
                        (why, now, now, r["id"], r["worker"], r["attempts"]))
                    if cur.rowcount == 1:
                        self._append(conn, r["id"], {"t": now, "event": "failed", "reason": why})
                continue
            if r["host"] == host and r["pid"] is not None and not pid_alive(r["pid"]):
                why = f"worker {r['worker']} (pid {r['pid']}) died"
            elif now - (r["heartbeat"] or 0) > stale_after_s:
                why = (f"worker {r['worker']} on {r['host']} sent no heartbeat for "
                       f"{now - (r['heartbeat'] or 0):.0f} s")
            else:
                continue
            why += f" during attempt {r['attempts']} of {r['max_attempts']}"
            with self.db.write() as conn:
                if r["attempts"] < r["max_attempts"]:
                    cur = conn.execute(
                        "UPDATE jobs SET state = 'queued', queued_at = ?, updated = ?, message = ?,"
                        " worker = NULL, pid = NULL, heartbeat = NULL WHERE id = ? AND state = 'running'"
                        " AND worker = ? AND attempts = ?",
                        (now, now, why + "; queued again", r["id"], r["worker"], r["attempts"]))
                    event = "requeued"
                else:
                    cur = conn.execute(
                        "UPDATE jobs SET state = 'failed', error = ?, finished = ?, updated = ?"
                        " WHERE id = ? AND state = 'running' AND worker = ? AND attempts = ?",
                        (why + "; no attempts left", now, now, r["id"], r["worker"], r["attempts"]))
                    event = "failed"
                if cur.rowcount == 1:
                    self._append(conn, r["id"], {"t": now, "event": event, "reason": why})
                    if event == "requeued":
                        requeued.append(r["id"])
        return requeued
