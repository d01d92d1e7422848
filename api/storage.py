"""The artefact store: content-addressed files (sha256) with their metadata in SQLite.

An artefact is written once and never changed: an upload is streamed into a temporary file
inside the store (hashing as it goes and stopping at the size limit), checked, and only then
moved into place with `os.replace`, so a reader never sees half a file and a rejected upload
leaves nothing behind. The file of artefact ``ab12…`` lives at ``artefacts/ab/ab12…``; the
only path component that comes from a request is the id, and `check_id` accepts nothing but
64 lowercase hex digits.
"""
from __future__ import annotations

import hashlib
import json
import os
import re
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

from api.db import Database
from api.errors import InvalidInput, NotFound, TooLarge

ID_PATTERN = r"^[0-9a-f]{64}$"
KIND_PATTERN = r"^[a-z][a-z0-9_]{0,31}$"
_ID = re.compile(ID_PATTERN)
_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._ -]{0,127}$")

#: Artefact kind -> media type of its content. Job kinds with a new kind of result add theirs
#: with `register_artefact_kind`.
MEDIA_TYPES = {"cloud": "application/octet-stream", "skeleton": "application/json",
               "match": "application/json", "joints": "application/json",
               # BVH text or glTF binary (meta "format" and the name's suffix tell which).
               "animation": "application/octet-stream",
               # A skinned, animated mesh: a transfer job's .glb result.
               "model": "model/gltf-binary"}


def register_artefact_kind(kind: str, media_type: str) -> None:
    if not re.match(KIND_PATTERN, kind):
        raise ValueError(f"artefact kind {kind!r} must be a short lowercase identifier")
    MEDIA_TYPES[kind] = media_type

_SCHEMA = """
CREATE TABLE IF NOT EXISTS artefacts (
    id TEXT PRIMARY KEY,
    kind TEXT NOT NULL,
    name TEXT NOT NULL,
    size INTEGER NOT NULL,
    created REAL NOT NULL,
    meta TEXT NOT NULL
);
CREATE INDEX IF NOT EXISTS artefacts_kind ON artefacts(kind, created);
"""


def check_id(ident: str, field: str = "path.artefact_id") -> str:
    """`ident` if it is a sha256 hex digest, else `InvalidInput` naming `field`."""
    if not isinstance(ident, str) or not _ID.match(ident):
        raise InvalidInput(f"{ident!r} is not an artefact id (64 lowercase hex digits)", field)
    return ident


def check_name(name: str, field: str = "query.name") -> str:
    """A display name: letters, digits, ``._ -``, no path separators, at most 128 characters."""
    if not _NAME.match(name) or ".." in name:
        raise InvalidInput(f"name {name!r} must be 1-128 characters of letters, digits and '._ -', "
                           "starting with a letter or digit, without '..' or path separators", field)
    return name


def json_default(v: object) -> object:
    """`json.dumps` default: numpy scalars and arrays as plain numbers and lists."""
    import numpy as np
    if isinstance(v, np.generic):
        return v.item()
    if isinstance(v, np.ndarray):
        return v.tolist()
    raise TypeError(f"{type(v).__name__} is not JSON serialisable")


@dataclass(frozen=True)
class Artefact:
    id: str
    kind: str
    name: str
    size: int
    created: float
    meta: dict = field(default_factory=dict)

    @property
    def media_type(self) -> str:
        return MEDIA_TYPES[self.kind]


class Upload:
    """A file being written into the store: hashed, size-bounded, removed unless committed."""

    def __init__(self, tmp_dir: Path, limit: int) -> None:
        fd, name = tempfile.mkstemp(dir=tmp_dir, prefix="upload-")
        self.path = Path(name)
        self._file = os.fdopen(fd, "wb")
        self._hash = hashlib.sha256()
        self.size = 0
        self.limit = limit

    def write(self, chunk: bytes) -> None:
        self.size += len(chunk)
        if self.size > self.limit:
            raise TooLarge(self.limit)
        self._hash.update(chunk)
        self._file.write(chunk)

    def finish(self) -> str:
        """Flush to disk (before checking the file); the sha256 hex digest of its content."""
        if not self._file.closed:
            self._file.flush()
            os.fsync(self._file.fileno())
            self._file.close()
        return self._hash.hexdigest()

    def discard(self) -> None:
        if not self._file.closed:
            self._file.close()
        self.path.unlink(missing_ok=True)


class ArtefactStore:
    """Artefact files under `root`, their metadata in `db`.

    Parameters
    ----------
    root : Path
        Store directory (``<data_dir>/artefacts``); ``tmp/`` inside it holds uploads in
        progress, on the same file system so the final rename is atomic.
    db : Database
    """

    def __init__(self, root: Path, db: Database) -> None:
        self.root = Path(root)
        self.tmp = self.root / "tmp"
        self.tmp.mkdir(parents=True, exist_ok=True)
        self.db = db
        self.db.connection().executescript(_SCHEMA)

    def path(self, ident: str) -> Path:
        check_id(ident)
        return self.root / ident[:2] / ident

    def begin(self, limit: int) -> Upload:
        return Upload(self.tmp, limit)

    def commit(self, upload: Upload, kind: str, name: str, meta: dict | None = None) -> Artefact:
        """Move a finished, checked upload into place and record it. Idempotent per content."""
        if kind not in MEDIA_TYPES:
            raise ValueError(f"unknown artefact kind {kind!r}")
        ident = upload.finish()
        final = self.path(ident)
        try:
            existing = self._row(ident)
            if existing is not None and final.exists():
                return existing
            final.parent.mkdir(exist_ok=True)
            os.replace(upload.path, final)
        finally:
            upload.discard()
        art = Artefact(ident, kind, name, upload.size, time.time(), meta or {})
        with self.db.write() as conn:
            conn.execute("INSERT OR IGNORE INTO artefacts VALUES (?, ?, ?, ?, ?, ?)",
                         (art.id, art.kind, art.name, art.size, art.created, json.dumps(art.meta)))
        return self._row(ident) or art

    def put_bytes(self, data: bytes, kind: str, name: str, meta: dict | None = None) -> Artefact:
        """Store `data` (a job's result) as an artefact."""
        up = self.begin(max(len(data), 1))
        try:
            up.write(data)
        except BaseException:
            up.discard()
            raise
        return self.commit(up, kind, name, meta)

    def put_json(self, doc: dict, kind: str, name: str, meta: dict | None = None) -> Artefact:
        """Store `doc` as strict JSON (numpy scalars and arrays become numbers and lists)."""
        return self.put_bytes(json.dumps(doc, allow_nan=False, default=json_default).encode(), kind, name, meta)

    def _row(self, ident: str) -> Artefact | None:
        rows = self.db.read("SELECT * FROM artefacts WHERE id = ?", (ident,))
        if not rows:
            return None
        r = rows[0]
        return Artefact(r["id"], r["kind"], r["name"], r["size"], r["created"], json.loads(r["meta"]))

    def get(self, ident: str, kind: str | None = None, field: str = "path.artefact_id") -> Artefact:
        """The artefact `ident` (of `kind`, if given); `NotFound` / `InvalidInput` otherwise."""
        check_id(ident, field)
        art = self._row(ident)
        if art is None or (kind is not None and art.kind != kind):
            raise NotFound(kind or "artefact", ident, field)
        return art

    def list(self, kind: str | None = None, limit: int = 50, offset: int = 0) -> tuple[list[Artefact], int]:
        where, args = ("WHERE kind = ?", (kind,)) if kind else ("", ())
        total = self.db.read(f"SELECT COUNT(*) FROM artefacts {where}", args)[0][0]
        rows = self.db.read(f"SELECT id FROM artefacts {where} ORDER BY created, id LIMIT ? OFFSET ?",
                            (*args, limit, offset))
        return [self._row(r["id"]) for r in rows], total

    def file_count(self) -> int:
        """Files in the store, uploads in progress included (tests use it to see that a
        rejected upload left nothing)."""
        return sum(1 for p in self.root.rglob("*") if p.is_file())
