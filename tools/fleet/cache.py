"""The fleet run's cache: one SQLite file (default ``<out>.cache.sqlite``) of analysed logs.

A result is keyed by SHA-256(content SHA-256 of the log, the options' fingerprint, the tool
version), so a file renamed or copied is not analysed again, and a changed file, DBC, params
file, option or analysis code is.  Hashing a file is the only per-file cost of a re-run: a
file whose (size, mtime_ns, inode) are those recorded at its last hashing keeps its recorded
content hash without being read.

Tables: ``files(path, size, mtime_ns, inode, sha256)`` (the stat pre-check),
``results(key, result)`` (the task's result as JSON) and ``tables(out, written, digest, size,
mtime_ns)``: the table last written for an --out, from which rows (`FleetRun.rows_digest`), so
that a re-run with nothing changed leaves a table that is still that file as it is.  Written by the run's main process
only; a commit every COMMIT_EVERY results, so that an interrupted run keeps what it did.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import sqlite3
from pathlib import Path

from dbc.errors import UsageError

COMMIT_EVERY = 50
_SCHEMA = """
CREATE TABLE IF NOT EXISTS files (path TEXT PRIMARY KEY, size INTEGER, mtime_ns INTEGER, inode INTEGER,
                                  sha256 TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS results (key TEXT PRIMARY KEY, result TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS tables (out TEXT PRIMARY KEY, written TEXT NOT NULL, digest TEXT NOT NULL,
                                   size INTEGER, mtime_ns INTEGER);
"""


def file_sha256(path, block: int = 1 << 20) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while chunk := f.read(block):
            h.update(chunk)
    return h.hexdigest()


def options_fingerprint(options, _memo={}) -> str:  # noqa: B006 - the memo is the point
    """SHA-256 of the options with the DBC's and params file's content instead of their paths."""
    fields = dataclasses.asdict(options)
    for name in ("dbc", "params"):
        p = fields[name]
        if p is not None:
            st = os.stat(p)
            key = (p, st.st_size, st.st_mtime_ns)
            if key not in _memo:
                _memo[key] = file_sha256(p)
            fields[name] = _memo[key]
    return hashlib.sha256(json.dumps(fields, sort_keys=True, default=list).encode()).hexdigest()


def _connect(path):
    """The cache at ``path`` (a file, or ":memory:"), its tables made where missing."""
    db = sqlite3.connect(str(path), timeout=30.0)
    db.executescript(_SCHEMA)
    return db


class ResultCache:
    """The SQLite cache (see the module docstring); ``None`` path: a cache in memory only."""

    def __init__(self, path):
        self.path = path
        try:
            self.db = _connect(":memory:" if path is None else path)
            self.by_path = {p: (s, m, i, h) for p, s, m, i, h in self.db.execute("SELECT * FROM files")}
        except sqlite3.Error as exc:
            raise UsageError(f"{path}: not a usable fleet cache ({exc}); remove it or give --cache") from None
        self._pending = 0

    def content_hash(self, path: Path) -> str:
        """The file's SHA-256, read only when its size, mtime or inode changed."""
        st = path.stat()
        key = str(path)
        known = self.by_path.get(key)
        if known and known[:3] == (st.st_size, st.st_mtime_ns, st.st_ino):
            return known[3]
        sha = file_sha256(path)
        self.by_path[key] = (st.st_size, st.st_mtime_ns, st.st_ino, sha)
        self.db.execute("INSERT OR REPLACE INTO files VALUES (?, ?, ?, ?, ?)",
                        (key, st.st_size, st.st_mtime_ns, st.st_ino, sha))
        return sha

    @staticmethod
    def key(content_sha: str, fingerprint: str, version: str) -> str:
        return hashlib.sha256(f"{content_sha}\0{fingerprint}\0{version}".encode()).hexdigest()

    def get_many(self, keys) -> dict:
        """{key: result} for the keys found."""
        out, keys = {}, list(keys)
        for i in range(0, len(keys), 500):
            part = keys[i:i + 500]
            q = f"SELECT key, result FROM results WHERE key IN ({','.join('?' * len(part))})"
            out.update((k, json.loads(r)) for k, r in self.db.execute(q, part))
        return out

    def put(self, key: str, result: dict) -> None:
        self.db.execute("INSERT OR REPLACE INTO results VALUES (?, ?)", (key, json.dumps(result, allow_nan=False)))
        self._pending += 1
        if self._pending >= COMMIT_EVERY:
            self.commit()

    def commit(self) -> None:
        self.db.commit()
        self._pending = 0

    def close(self) -> None:
        self.commit()
        self.db.close()


def table_up_to_date(cache_path, out, digest: str) -> Path | None:
    """The table written for ``out`` from the rows of ``digest`` (a .csv where pyarrow was
    missing), where that file is still as it was written (size, mtime); else None."""
    try:
        db = _connect(cache_path)
        try:
            row = db.execute("SELECT written, digest, size, mtime_ns FROM tables WHERE out = ?",
                             (str(Path(out).resolve()),)).fetchone()
        finally:
            db.close()
        if row is None or row[1] != digest:
            return None
        st = os.stat(row[0])
    except (sqlite3.Error, OSError):
        return None
    return Path(row[0]) if (st.st_size, st.st_mtime_ns) == (row[2], row[3]) else None


def record_table(cache_path, out, written, digest: str) -> None:
    """Note that ``written`` (the table for ``out``) holds the rows of ``digest``."""
    try:
        st = os.stat(written)
        db = _connect(cache_path)
        try:
            with db:
                db.execute("INSERT OR REPLACE INTO tables VALUES (?, ?, ?, ?, ?)",
                           (str(Path(out).resolve()), str(Path(written).resolve()), digest, st.st_size,
                            st.st_mtime_ns))
        finally:
            db.close()
    except (sqlite3.Error, OSError):
        pass                                # (not recorded: the next run writes the table again)
