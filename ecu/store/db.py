"""The ECU's store: one SQLite database (stdlib sqlite3, WAL), one transaction per write.

Durability: WAL with synchronous=NORMAL (the default here): a committed write is in the WAL
file before `record()` returns, so a killed ECU never loses it; a power loss or OS crash may
lose the last commits (never the store's consistency).  synchronous=FULL (an fsync per write)
is the option for that: its cost is the disk's fsync latency, 0.1-15 ms on the shared build
machines, on the report tick (tools.bench --only store measures both).  The WAL is checked
into the database (a checkpoint: an fsync or two) by a thread of the store's own, every
CHECKPOINT_EVERY writes, so that no write waits for one; at close() SQLite checks it in and
removes it.

* `starts`: the append-only start history (triggers refuse UPDATE and DELETE), one row per
  start: its persistent start id (only increases, across ECU lives), time, status
  (`accepted`, `rejected`, `aborted`), params_accepted, reasons (JSON), the learned values
  (the adopted set of an accepted start, the rejected estimates of a rejected one) and the
  whole report as JSON.
* `learned`: a view, the latest accepted start's values (rejected ones never reach it).
* `meta`: `last_start_id` (written when a start begins, so that an id is never used twice,
  even by a start that was never reported), `created`, and where a JSON store was imported.

Opening (`Store.load`) takes an exclusive lock (flock on `<path>.lock`, held for the store's
life: a second ECU gets StoreLocked), refuses a symbolic link, a special file, a file it may
not read and write, or another program's SQLite database (StoreError, the file left as it is),
imports a version-1 JSON store (ecu.store.jsonv1; the original kept as
`<path>.json-migrated-<UTC time>`), and moves a corrupt file aside to
`<path>.corrupt-<UTC time>` (StoreCorrupt; never overwritten).
"""
from __future__ import annotations

import fcntl
import json
import os
import sqlite3
import stat
import threading
import time
from pathlib import Path

from ..model import DrivetrainModel
from .base import (LEARNED, StoreCorrupt, StoreError, StoreLocked, check_learned, clean, file_kind,
                   finite, fsync_dir, keep_as)
from .jsonv1 import read_json_store

CHECKPOINT_EVERY = 100     # writes (~370 WAL pages, 1.5 MB); SQLite's own would be 1000 pages
SCHEMA_VERSION = 2          # PRAGMA user_version; the JSON store was version 1
APPLICATION_ID = 0x54454355     # PRAGMA application_id, "TECU": this program's database
SQLITE_HEADER = b"SQLite format 3\x00"
STATUSES = ("accepted", "rejected", "aborted")
COLUMNS = ("start_id", "time", "status", "params_accepted", "reasons", *LEARNED, "report")
COMPANIONS = ("-wal", "-shm", "-journal")   # SQLite's files next to a database

SCHEMA = f"""
CREATE TABLE starts (
    start_id INTEGER PRIMARY KEY,
    time REAL NOT NULL,
    status TEXT NOT NULL CHECK (status IN {STATUSES!r}),
    params_accepted INTEGER NOT NULL CHECK (params_accepted IN (0, 1)),
    reasons TEXT NOT NULL,
    keq REAL, gear_ratio REAL, inertia_isg REAL, inertia_ice REAL,
    report TEXT NOT NULL
);
CREATE INDEX starts_by_status ON starts (status, start_id);
CREATE TRIGGER starts_ids_increase BEFORE INSERT ON starts
    WHEN NEW.start_id <= (SELECT COALESCE(MAX(start_id), 0) FROM starts)
    BEGIN SELECT RAISE(ABORT, 'start ids only increase'); END;
CREATE TRIGGER starts_no_update BEFORE UPDATE ON starts
    BEGIN SELECT RAISE(ABORT, 'the start history is append-only'); END;
CREATE TRIGGER starts_no_delete BEFORE DELETE ON starts
    BEGIN SELECT RAISE(ABORT, 'the start history is append-only'); END;
CREATE VIEW learned AS
    SELECT start_id, time, keq, gear_ratio, inertia_isg, inertia_ice FROM starts
    WHERE status = 'accepted' ORDER BY start_id DESC LIMIT 1;
CREATE TABLE meta (key TEXT PRIMARY KEY, value);
PRAGMA application_id = {APPLICATION_ID};
PRAGMA user_version = {SCHEMA_VERSION};
"""
INSERT = f"INSERT INTO starts ({', '.join(COLUMNS)}) VALUES ({', '.join('?' * len(COLUMNS))})"


def _uri(path: Path, mode: str) -> str:
    return f"{path.absolute().as_uri()}?mode={mode}&nofollow=1"


def _sqlite_message(path, exc: sqlite3.Error) -> tuple[bool, str]:
    """(corrupt?, one line) for an sqlite3 error."""
    code = (getattr(exc, "sqlite_errorcode", 0) or 0) & 0xFF
    corrupt = code in (sqlite3.SQLITE_CORRUPT, sqlite3.SQLITE_NOTADB)
    return corrupt, f"{path}: {'corrupt store' if corrupt else 'store error'} ({' '.join(str(exc).split())})"


def check_path(path: Path) -> bool:
    """True if a file is at `path` (False: none yet); StoreError for a symbolic link or a
    special file, which the store never reads, follows, moves or replaces."""
    try:
        mode = os.lstat(path).st_mode
    except FileNotFoundError:
        return False
    except PermissionError:
        raise StoreError(f"{path}: permission denied: the ECU may not reach its store's folder; "
                         "the file is left as it is") from None
    except OSError as exc:
        raise StoreError(f"{path}: cannot open the store: {exc.strerror or exc}") from None
    if stat.S_ISLNK(mode):
        raise StoreError(f"{path}: a symbolic link; the store is never followed through a link "
                         "(give the real file's path)")
    if not stat.S_ISREG(mode):
        raise StoreError(f"{path}: {file_kind(mode)}, not a regular file, not loaded")
    return True


def _header(path: Path, write: bool) -> bytes:
    """The file's first 16 bytes; StoreError (not 'corrupt': the file is left as it is) when
    this process may not read (and, with `write`, write) it."""
    flags = (os.O_RDWR if write else os.O_RDONLY) | os.O_NOFOLLOW | os.O_NONBLOCK | getattr(os, "O_CLOEXEC", 0)
    try:
        fd = os.open(path, flags)
    except PermissionError:
        need = "read and write" if write else "read"
        raise StoreError(f"{path}: permission denied: the ECU must {need} its store; "
                         "the file is left as it is") from None
    except OSError as exc:
        raise StoreError(f"{path}: cannot open the store: {exc.strerror or exc}") from None
    try:
        if not stat.S_ISREG(os.fstat(fd).st_mode):
            raise StoreError(f"{path}: not a regular file, not loaded")
        return os.read(fd, len(SQLITE_HEADER))
    except OSError as exc:
        raise StoreError(f"{path}: cannot read the store: {exc.strerror or exc}") from None
    finally:
        os.close(fd)


def _create_private(path: Path) -> None:
    """An empty file, mode 0600 whatever the umask, before SQLite opens it: SQLite gives its
    -wal and -shm files the database's mode."""
    try:
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW | getattr(os, "O_CLOEXEC", 0), 0o600)
    except FileExistsError:
        return
    os.fchmod(fd, 0o600)
    os.close(fd)


def row_dict(row) -> dict:
    """A `starts` row as a dict, its JSON columns parsed."""
    d = dict(zip(COLUMNS, row))
    d["params_accepted"] = bool(d["params_accepted"])
    d["reasons"] = json.loads(d["reasons"])
    d["report"] = json.loads(d["report"])
    return d


def _learned_of(conn) -> tuple[int | None, dict | None]:
    row = conn.execute(f"SELECT start_id, {', '.join(LEARNED)} FROM learned").fetchone()
    return (None, None) if row is None else (row[0], dict(zip(LEARNED, row[1:])))


def _last_start_id(conn) -> int:
    (top,) = conn.execute("SELECT COALESCE(MAX(start_id), 0) FROM starts").fetchone()
    row = conn.execute("SELECT value FROM meta WHERE key = 'last_start_id'").fetchone()
    begun = row[0] if row and isinstance(row[0], int) else 0
    return max(int(top), begun)


def _check_schema(path, conn) -> None:
    """StoreError for another program's database or a newer schema; left as it is."""
    (app,) = conn.execute("PRAGMA application_id").fetchone()
    (version,) = conn.execute("PRAGMA user_version").fetchone()
    if app != APPLICATION_ID:
        raise StoreError(f"{path}: an SQLite database, but not an ECU store (application_id "
                         f"{app:#x}); not used, left as it is")
    if version != SCHEMA_VERSION:
        raise StoreError(f"{path}: an ECU store of schema version {version}, this ECU reads "
                         f"{SCHEMA_VERSION}; not used, left as it is")


def open_readonly(path) -> sqlite3.Connection:
    """A connection that only reads (query_only) the ECU store at `path`, without the lock
    (WAL lets it read while an ECU writes); StoreError if there is none."""
    path = Path(path)
    if not check_path(path):
        raise StoreError(f"{path}: no such file")
    head = _header(path, write=False)
    if head != SQLITE_HEADER:
        raise StoreError(f"{path}: not an SQLite ECU store" + (
            " (a JSON store of an earlier version: run the ECU once with --store on it to import it)"
            if head[:1] in (b"{", b" ", b"\n") else ""))
    # read-write where allowed (only SELECTs are run), so that closing cleans up SQLite's -wal/-shm
    mode = "rw" if os.access(path, os.W_OK) and os.access(path.parent, os.W_OK) else "ro"
    try:
        conn = sqlite3.connect(_uri(path, mode), uri=True, isolation_level=None, timeout=1.0)
        conn.execute("PRAGMA query_only = 1")
        _check_schema(path, conn)
    except sqlite3.Error as exc:
        raise StoreError(_sqlite_message(path, exc)[1]) from None
    return conn


def read_store(path) -> dict:
    """Everything in the store at `path`: {"learned", "learned_start_id", "last_start_id",
    "meta", "starts": [row dicts, by start id]}, read without taking the lock."""
    conn = open_readonly(path)
    try:
        sid, learned = _learned_of(conn)
        return {"path": str(path), "learned": learned, "learned_start_id": sid,
                "last_start_id": _last_start_id(conn),
                "meta": dict(conn.execute("SELECT key, value FROM meta ORDER BY key")),
                "starts": [row_dict(r) for r in conn.execute(f"SELECT {', '.join(COLUMNS)} FROM starts ORDER BY start_id")]}
    except (sqlite3.Error, ValueError) as exc:
        raise StoreError(f"{path}: cannot read the store ({' '.join(str(exc).split())})") from None
    finally:
        conn.close()


def _json_row(start_id: int, entry: dict) -> tuple:
    """A `starts` row for one history entry of a JSON store (its start id renumbered: the JSON
    store restarted them with every ECU life; the old one stays in the report as json_start_id)."""
    accepted = entry.get("params_accepted") is True
    reasons = entry.get("reasons")
    reasons = [str(r) for r in reasons] if isinstance(reasons, list) else []
    report = clean({**entry, "start_id": start_id, "json_start_id": entry.get("start_id")})
    return (start_id, finite(entry.get("time")) or 0.0, "accepted" if accepted else "rejected", int(accepted),
            json.dumps(reasons), *(finite(entry.get(k)) for k in LEARNED), json.dumps(report))


class _Checkpointer(threading.Thread):
    """Checks the WAL into the database when woken, on its own connection (sqlite3 releases
    the GIL while SQLite works and waits for the disk: the ECU's tick goes on meanwhile)."""

    def __init__(self, uri: str):
        super().__init__(name="store-checkpoint", daemon=True)
        self.uri, self.wake, self.stopping, self.errors = uri, threading.Event(), False, 0

    def run(self) -> None:
        conn = sqlite3.connect(self.uri, uri=True, isolation_level=None, timeout=1.0)
        try:
            while True:
                self.wake.wait()
                self.wake.clear()
                if self.stopping:
                    return
                try:
                    conn.execute("PRAGMA wal_checkpoint(PASSIVE)").fetchall()
                except sqlite3.Error:
                    self.errors += 1        # the next one retries; close() checks everything in
        finally:
            conn.close()

    def stop(self) -> None:
        self.stopping = True
        self.wake.set()
        self.join()


class Store:
    """The ECU's store at `path`: `load()` opens it (and must come first), `record()` /
    `record_aborted()` / `begin()` write one transaction each, `close()` releases it."""

    def __init__(self, path: str | Path, synchronous: str = "NORMAL"):
        if synchronous not in ("NORMAL", "FULL"):
            raise ValueError(f"synchronous must be NORMAL or FULL, not {synchronous!r}")
        self.path = Path(path)
        self.synchronous = synchronous
        self.learned: dict | None = None
        self.last_start_id = 0
        self.migrated_to: Path | None = None    # where an imported JSON store was kept
        self.migrated_starts = 0
        self.conn: sqlite3.Connection | None = None
        self.lock_fd: int | None = None
        self.checkpointer: _Checkpointer | None = None
        self.writes = 0

    # ---- opening ------------------------------------------------------------------------
    @property
    def lock_path(self) -> Path:
        return self.path.with_name(self.path.name + ".lock")

    def _lock(self) -> None:
        flags = os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW | getattr(os, "O_CLOEXEC", 0)
        try:
            fd = os.open(self.lock_path, flags, 0o600)
        except OSError as exc:
            raise StoreError(f"{self.path}: cannot create its lock file {self.lock_path}: "
                             f"{exc.strerror or exc}") from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            holder = os.read(fd, 32).decode("ascii", "replace").strip()
            os.close(fd)
            raise StoreLocked(f"{self.path}: in use by another ECU"
                              + (f" (process {holder})" if holder.isdigit() else "")
                              + f"; one ECU per store (lock: {self.lock_path})") from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        self.lock_fd = fd

    def load(self) -> dict | None:
        """Open the store (created if absent) and return its learned set (None: none yet).

        Raises StoreLocked, StoreError (the file left as it is) or StoreCorrupt (the file moved
        aside: a new Store at the path then starts afresh)."""
        if self.conn is not None:
            return self.learned
        check_path(self.path)
        directory = self.path.parent
        directory.mkdir(parents=True, exist_ok=True)
        self._lock()
        try:
            if check_path(self.path):
                head = _header(self.path, write=True)
                if head and head != SQLITE_HEADER:
                    self._import_json()
            self._open()
        except BaseException:
            self.close()
            raise
        return self.learned

    def _corrupt(self, message: str) -> StoreCorrupt:
        """Move the file (and SQLite's files beside it) aside; the error to raise."""
        if self.conn is not None:
            self.conn.close()
            self.conn = None
        target = keep_as(self.path, "corrupt", move=True)
        for suffix in COMPANIONS:
            side = self.path.with_name(self.path.name + suffix)
            if side.is_file() and not side.is_symlink():
                os.rename(side, target.with_name(target.name + suffix))
        return StoreCorrupt(f"{' '.join(message.split())}; moved aside to {target.name}", target)

    def _import_json(self) -> None:
        """A version-1 JSON store at the path: built as SQLite beside it, the JSON kept as
        `<path>.json-migrated-<time>` (a hard link made before the new store replaces the path:
        killed half-way, the next start imports it again)."""
        try:
            learned, history = read_json_store(self.path)
        except StoreError as exc:
            raise self._corrupt(str(exc)) from None
        tmp = self.path.with_name(f".{self.path.name}.importing")
        for suffix in ("",) + COMPANIONS:
            tmp.with_name(tmp.name + suffix).unlink(missing_ok=True)      # a killed import's
        _create_private(tmp)
        conn = sqlite3.connect(_uri(tmp, "rw"), uri=True, isolation_level=None)
        try:
            conn.execute("PRAGMA journal_mode=DELETE")
            conn.executescript(f"BEGIN IMMEDIATE; {SCHEMA} COMMIT;")
            rows = [_json_row(i, h) for i, h in enumerate(history, 1)]
            conn.execute("BEGIN IMMEDIATE")
            conn.executemany(INSERT, rows)
            if learned is not None and _learned_of(conn)[1] != learned:
                # the JSON's learned set is not its last accepted entry (the history was capped)
                n = len(rows) + 1
                report = {"start_id": n, "imported": "the JSON store's learned set", "learned": learned}
                conn.execute(INSERT, (n, time.time(), "accepted", 1, json.dumps(["imported from the JSON store"]),
                                      *(learned[k] for k in LEARNED), json.dumps(report)))
                rows.append(None)
            conn.execute("INSERT INTO meta VALUES ('last_start_id', ?), ('created', ?), ('imported_from', ?)",
                         (len(rows), time.time(), str(self.path)))
            conn.execute("COMMIT")
        finally:
            conn.close()
        kept = keep_as(self.path, "json-migrated", move=False)
        os.replace(tmp, self.path)
        fsync_dir(self.path.parent)
        self.migrated_to, self.migrated_starts = kept, len(history)

    def _open(self) -> None:
        _create_private(self.path)
        try:
            # busy timeout: only this store's own checkpointer and lock-free readers share the file
            conn = sqlite3.connect(_uri(self.path, "rw"), uri=True, isolation_level=None, timeout=0.1)
        except sqlite3.Error as exc:
            raise StoreError(_sqlite_message(self.path, exc)[1]) from None
        self.conn = conn
        try:
            conn.execute("PRAGMA journal_mode=WAL")
            conn.execute(f"PRAGMA synchronous={self.synchronous}")
            fresh = conn.execute("SELECT COUNT(*) FROM sqlite_master").fetchone()[0] == 0
            if fresh:
                conn.executescript(f"BEGIN IMMEDIATE; {SCHEMA} INSERT INTO meta VALUES ('last_start_id', 0), "
                                   f"('created', {time.time()!r}); COMMIT;")
                fsync_dir(self.path.parent)
            _check_schema(self.path, conn)
            check = conn.execute("PRAGMA quick_check(1)").fetchone()[0]
            if check != "ok":
                raise self._corrupt(f"{self.path}: corrupt store (quick_check: {check})")
            sid, learned = _learned_of(conn)
            if learned is not None:
                try:
                    learned = check_learned(self.path, learned)
                except StoreError as exc:
                    raise self._corrupt(f"{exc} (start {sid})") from None
            self.learned, self.last_start_id = learned, _last_start_id(conn)
            conn.execute("PRAGMA wal_autocheckpoint = 0")        # the checkpointer's job
        except sqlite3.Error as exc:
            corrupt, message = _sqlite_message(self.path, exc)
            raise (self._corrupt(message) if corrupt else StoreError(message)) from None
        self.checkpointer = _Checkpointer(_uri(self.path, "rw"))
        self.checkpointer.start()

    def close(self) -> None:
        """Close the database (SQLite checkpoints and removes its -wal file) and the lock."""
        if self.checkpointer is not None:
            self.checkpointer.stop()
            self.checkpointer = None
        if self.conn is not None:
            self.conn.close()
            self.conn = None
        if self.lock_fd is not None:
            os.close(self.lock_fd)
            self.lock_fd = None

    def __enter__(self):
        self.load()
        return self

    def __exit__(self, *exc):
        self.close()

    # ---- writing ------------------------------------------------------------------------
    def _write(self, statements) -> None:
        """One transaction; StoreError (naming the file) if it fails (nothing of it written)."""
        if self.conn is None:
            raise StoreError(f"{self.path}: the store is not open (load() first)")
        try:
            self.conn.execute("BEGIN IMMEDIATE")
            try:
                for sql, args in statements:
                    self.conn.execute(sql, args)
            except BaseException:
                self.conn.execute("ROLLBACK")
                raise
            self.conn.execute("COMMIT")
        except sqlite3.Error as exc:
            raise StoreError(f"{self.path}: store write failed: {' '.join(str(exc).split())}") from None
        self.writes += 1
        if self.checkpointer is not None and self.writes % CHECKPOINT_EVERY == 0:
            self.checkpointer.wake.set()

    def _bump(self, start_id: int):
        return ("UPDATE meta SET value = MAX(value, ?) WHERE key = 'last_start_id'", (start_id,))

    def begin(self, start_id: int) -> None:
        """A start began: its id is used (a later ECU life never gives it again)."""
        self._write([self._bump(int(start_id))])
        self.last_start_id = max(self.last_start_id, int(start_id))

    def record(self, report: dict, learned: dict | None) -> None:
        """One analysed start (a StartReport.to_dict()): accepted with the `learned` set it
        adopted, or rejected (learned None: its estimates kept apart, not in the view)."""
        sid = int(report["start_id"])
        values = {k: float(v) for k, v in learned.items()} if learned is not None else None
        status = "accepted" if values is not None else "rejected"
        reasons = [str(r) for r in report.get("reasons") or ()]
        row = (sid, time.time(), status, 1 if report.get("params_accepted") else 0, json.dumps(reasons),
               *(finite((values or report).get(k)) for k in LEARNED),
               json.dumps(clean(report), allow_nan=False))
        self._write([(INSERT, row), self._bump(sid)])
        if values is not None:
            self.learned = values
        self.last_start_id = max(self.last_start_id, sid)

    def record_aborted(self, start_id: int, t: float, reason: str) -> None:
        """A start that gave no result (StartAborted)."""
        sid = int(start_id)
        report = clean({"start_id": sid, "t": t, "reason": reason, "aborted": True})
        self._write([(INSERT, (sid, time.time(), "aborted", 0, json.dumps([str(reason)]),
                               None, None, None, None, json.dumps(report))), self._bump(sid)])
        self.last_start_id = max(self.last_start_id, sid)

    def append_rows(self, rows) -> None:
        """Append many `starts` rows (tuples in COLUMNS order) in one transaction (executemany):
        for imports and for building large test and benchmark stores."""
        if self.conn is None:
            raise StoreError(f"{self.path}: the store is not open (load() first)")
        try:
            self.conn.execute("BEGIN IMMEDIATE")
            self.conn.executemany(INSERT, rows)
            self.conn.execute("COMMIT")
        except sqlite3.Error as exc:
            if self.conn.in_transaction:
                self.conn.execute("ROLLBACK")
            raise StoreError(f"{self.path}: store write failed: {' '.join(str(exc).split())}") from None
        self.last_start_id = _last_start_id(self.conn)
        self.learned = _learned_of(self.conn)[1]

    # ---- reading ------------------------------------------------------------------------
    def starts(self, status: str | None = None) -> list[dict]:
        """The start history (row dicts by start id), or only the starts of one status."""
        if self.conn is None:
            raise StoreError(f"{self.path}: the store is not open (load() first)")
        sql = f"SELECT {', '.join(COLUMNS)} FROM starts" + (" WHERE status = ?" if status else "")
        return [row_dict(r) for r in self.conn.execute(sql + " ORDER BY start_id", (status,) if status else ())]

    def recent_learned(self, n: int) -> list[dict]:
        """The learned values of the last n accepted starts, oldest first (no reports read)."""
        if self.conn is None:
            raise StoreError(f"{self.path}: the store is not open (load() first)")
        rows = self.conn.execute(f"SELECT {', '.join(LEARNED)} FROM starts WHERE status = 'accepted' "
                                 "ORDER BY start_id DESC LIMIT ?", (int(n),)).fetchall()
        return [dict(zip(LEARNED, r)) for r in reversed(rows)]

    def apply(self, model: DrivetrainModel) -> DrivetrainModel:
        return model.with_learned(**self.learned) if self.learned else model
