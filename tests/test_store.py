"""The SQLite store (ecu.store): persistent start ids across ECU lives, the lock, corrupt,
unreadable and linked stores, the JSON import, persisted before sent, the dump/export CLI.

Real files and real processes; the ECU service runs in-process over the real plant's frames
on their own clock (tools.rig.replay_bus), so these tests need no bus.  The store under
SIGKILL is in test_reliability_files.py and test_reliability.py."""
from __future__ import annotations

import csv
import io
import json
import os
import shutil
import sqlite3
import subprocess
import sys
import tempfile
from pathlib import Path

import pytest

import dbc
from ecu.store import Store, StoreCorrupt, StoreError, StoreLocked, read_store
from tools.rig.replay_bus import ReplayBus, drive

ROOT = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "PYTHONPATH": str(ROOT)}
LEARNED = {"keq": 1585.0, "gear_ratio": 2.1, "inertia_isg": 0.0876, "inertia_ice": 0.38}
RESULT_IDS = {0x210, 0x211, 0x212, 0x213}


def _frames(starts: int):
    from plant.can_front import FrameEncoder
    from plant.params import PlantParams
    from plant.simulate import simulate

    enc = FrameEncoder(dbc.load())
    return [m for s in simulate(PlantParams(), starts=starts, idle_s=0.3, initial_rest_s=0.2) for m in enc.encode(s)]


@pytest.fixture(scope="module")
def two_starts():
    return _frames(2)


def _life(frames, store: Store, bus=None, tick_s=0.02):
    """One ECU life over `frames` on their clock: (events, frames sent, service)."""
    from ecu.pipeline import EcuPipeline
    from ecu.service import EcuService

    bus, events = (bus if bus is not None else ReplayBus()), []
    svc = EcuService(bus, EcuPipeline(), store=store, emit=events.append)
    drive(svc, bus, frames, tick_s, 20)
    return events, bus.sent, svc


def _db(tmp_path):
    return tmp_path / "ecu.db"


# ---- start ids -------------------------------------------------------------------------------

def test_start_ids_go_on_across_ecu_lives_on_the_bus_and_in_the_json_lines(tmp_path, two_starts):
    path, seen = _db(tmp_path), []
    for life in range(2):
        with Store(path) as store:
            events, sent, _ = _life(two_starts, store)
        reports = [e for e in events if e["event"] == "report"]
        assert [e["start_id"] for e in events if e["event"] == "start_begun"] == [2 * life + 1, 2 * life + 2]
        assert [r["start_id"] for r in reports] == [2 * life + 1, 2 * life + 2]
        bus_ids = sorted({dbc.load().decode_message(m.arbitration_id, m.data)["StartId"]
                          for m in sent if m.arbitration_id == 0x212})
        assert bus_ids == [2 * life + 1, 2 * life + 2]
        seen += [r["start_id"] for r in reports]
    data = read_store(path)
    assert [r["start_id"] for r in data["starts"]] == seen == [1, 2, 3, 4]
    assert data["last_start_id"] == 4 and all(r["status"] == "accepted" for r in data["starts"])
    assert data["learned"] == {k: data["starts"][-1][k] for k in LEARNED}


def test_a_begun_start_uses_its_id_even_if_it_never_ends(tmp_path, two_starts):
    """A start begun, then the ECU gone (its frames cut mid-start): the next life goes on after it."""
    path = _db(tmp_path)
    cut = [m for m in two_starts if m.timestamp < 1.0]       # the first start begins, never ends
    with Store(path) as store:
        events, _, _ = _life(cut, store)
    assert [e["start_id"] for e in events if e["event"] == "start_begun"] == [1]
    assert not [e for e in events if e["event"] == "report"]
    with Store(path) as store:
        assert store.last_start_id == 1
        events, _, _ = _life(two_starts, store)
    assert [e["start_id"] for e in events if e["event"] == "report"] == [2, 3]


def test_aborted_and_rejected_starts_are_kept_apart_from_the_learned_view(tmp_path):
    path = _db(tmp_path)
    with Store(path) as s:
        s.begin(1)
        s.record({"start_id": 1, "params_accepted": True, "reasons": [], **LEARNED}, LEARNED)
        s.record_aborted(2, 3.5, "engine stalled at 40 rpm")
        s.record({"start_id": 3, "params_accepted": False, "reasons": ["learning rejected: i off"],
                  **{**LEARNED, "gear_ratio": 2.2}}, None)
        assert s.learned == LEARNED
        assert [(r["start_id"], r["status"]) for r in s.starts()] == [(1, "accepted"), (2, "aborted"), (3, "rejected")]
        assert s.starts("rejected")[0]["gear_ratio"] == 2.2          # its estimate, kept apart
        with pytest.raises(StoreError, match="start ids only increase"):
            s.record({"start_id": 3, "params_accepted": True, "reasons": []}, LEARNED)
        for sql in ("DELETE FROM starts", "UPDATE starts SET status = 'accepted' WHERE start_id = 3"):
            with pytest.raises(sqlite3.DatabaseError, match="append-only"):
                s.conn.execute(sql)
    data = read_store(path)
    assert data["learned"] == LEARNED and data["learned_start_id"] == 1 and data["last_start_id"] == 3


# ---- persisted before sent ---------------------------------------------------------------------

class CheckingBus(ReplayBus):
    """A replay bus that, as each result frame leaves, reads the store from another connection."""

    def __init__(self, path):
        super().__init__()
        self.path, self.checked = path, []

    def send(self, msg, timeout=None):
        if msg.arbitration_id in RESULT_IDS:
            sid = dbc.load().decode_message(msg.arbitration_id, msg.data)["StartId"]
            self.checked.append((sid, [r["start_id"] for r in read_store(self.path)["starts"]]))
        super().send(msg, timeout)


def test_a_start_is_in_the_store_before_its_result_frames_are_sent(tmp_path, two_starts):
    path = _db(tmp_path)
    bus = CheckingBus(path)
    with Store(path) as store:
        events, _, _ = _life(two_starts, store, bus=bus)
    assert len([e for e in events if e["event"] == "report"]) == 2
    assert len(bus.checked) == 8            # 4 result frames per start
    assert all(sid in stored for sid, stored in bus.checked), bus.checked
    assert bus.checked[0] == (1, [1])        # the first start's first frame: it alone is stored


# ---- the lock ---------------------------------------------------------------------------------

def test_a_second_store_object_on_the_same_file_is_refused(tmp_path):
    path = _db(tmp_path)
    first = Store(path)
    first.load()
    try:
        with pytest.raises(StoreLocked, match=rf"{path}: in use by another ECU \(process {os.getpid()}\); one ECU per store"):
            Store(path).load()
    finally:
        first.close()
    with Store(path):           # released with close()
        pass


def _ecu(*args, timeout=60):
    return subprocess.Popen([sys.executable, "-m", "ecu", "-i", "virtual", "-c", "store-test", *args],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=ENV)


def _first_events(*args, n=2):
    """The ECU's first n JSON lines, then SIGTERM: (events, exit status)."""
    p = _ecu(*args)
    try:
        events = [json.loads(p.stdout.readline()) for _ in range(n)]
    finally:
        p.terminate()
        p.communicate(timeout=30)
    return events, p.returncode


def test_a_second_ecu_process_on_the_same_store_refuses_to_start(tmp_path):
    path = _db(tmp_path)
    first = _ecu("--store", str(path))
    try:
        line = first.stdout.readline()
        assert json.loads(line)["event"] == "ready", line + first.stderr.read()
        second = subprocess.run([sys.executable, "-m", "ecu", "-i", "virtual", "--store", str(path)],
                                capture_output=True, text=True, env=ENV, timeout=60)
        err = second.stderr.strip().splitlines()
        assert second.returncode == 2 and len(err) == 1, second.stderr
        assert err[0] == f"error: {path}: in use by another ECU (process {first.pid}); one ECU per store " \
                         f"(lock: {path}.lock)"
        assert second.stdout == ""
    finally:
        first.terminate()
        first.communicate(timeout=30)
    assert first.returncode == 0
    assert not Path(f"{path}-wal").exists()      # closed cleanly: SQLite removed its WAL


# ---- corrupt, unreadable, linked ----------------------------------------------------------------

def _corrupt_sqlite(path: Path) -> bytes:
    """A real store whose pages after the header were overwritten."""
    with Store(path) as s:
        s.append_rows([(i, 0.0, "rejected", 0, "[]", None, None, None, None, "{}") for i in range(1, 2000)])
    data = bytearray(path.read_bytes())
    data[4096:len(data) - 4096] = b"\xa5" * (len(data) - 8192)
    path.write_bytes(bytes(data))
    return bytes(data)


@pytest.mark.parametrize("case", ["sqlite pages overwritten", "sqlite header then garbage", "json garbage",
                                  "implausible learned row"])
def test_a_corrupt_store_is_moved_aside_never_overwritten(tmp_path, case):
    path = _db(tmp_path)
    if case == "sqlite pages overwritten":
        original = _corrupt_sqlite(path)
    elif case == "sqlite header then garbage":
        original = b"SQLite format 3\x00" + os.urandom(5000)
        path.write_bytes(original)
    elif case == "json garbage":
        original = b'{"version": 1, "learned": '
        path.write_bytes(original)
    else:
        with Store(path) as s:
            s.append_rows([(1, 0.0, "accepted", 1, "[]", 1e9, 2.1, 0.0876, 0.38, "{}")])
        original = path.read_bytes()
    with pytest.raises(StoreCorrupt) as err:
        Store(path).load()
    moved = err.value.moved_to
    text = str(err.value)
    assert text.startswith(f"{path}: ") and "\n" not in text and text.endswith(f"moved aside to {moved.name}")
    assert moved.name.startswith("ecu.db.corrupt-20") and moved.read_bytes() == original
    assert not path.exists()
    with Store(path) as fresh:           # a fresh store at the path
        assert fresh.learned is None and fresh.starts() == []
    with pytest.raises(StoreCorrupt) as again:       # a second one gets a name of its own
        path.unlink()
        path.write_bytes(b"{ nope")
        Store(path).load()
    assert again.value.moved_to != moved and moved.read_bytes() == original


def test_the_ecu_moves_a_corrupt_store_aside_and_says_so(tmp_path):
    path = _db(tmp_path)
    path.write_bytes(b"SQLite format 3\x00" + b"\x00" * 3000)
    (fault, ready), _ = _first_events("--store", str(path))
    assert fault["event"] == "fault" and "corrupt store" in fault["fault"] and "nominal" in fault["fault"]
    assert Path(fault["moved_to"]).read_bytes() == b"SQLite format 3\x00" + b"\x00" * 3000
    assert ready["event"] == "ready" and ready["from_store"] is False
    assert read_store(path)["starts"] == []


def _load_as_other_user(path: Path) -> str:
    """Store(path).load() in a child that cannot read the file: the error text ('' if none)."""
    r, w = os.pipe()
    pid = os.fork()
    if pid == 0:
        os.close(r)
        text = ""
        try:
            if os.geteuid() == 0:        # root reads a mode-000 file: be nobody
                os.setgid(65534)
                os.setuid(65534)
            Store(path).load()
        except StoreError as exc:
            text = f"{type(exc).__name__}: {exc}"
        except BaseException as exc:  # noqa: BLE001 - reported to the parent
            text = f"unexpected {type(exc).__name__}: {exc}"
        os.write(w, text.encode())
        os._exit(0)
    os.close(w)
    os.waitpid(pid, 0)
    with os.fdopen(r, "rb") as pipe:
        return pipe.read().decode()


def test_a_permission_error_is_reported_as_such_and_the_file_left_as_it_is():
    # a folder that the child (nobody, when the tests run as root) may reach: not pytest's tmp_path (0700)
    d = Path(tempfile.mkdtemp(prefix="store-permission-"))
    try:
        d.chmod(0o777)
        path = d / "ecu.db"
        with Store(path) as s:
            s.record({"start_id": 1, "params_accepted": True, "reasons": []}, LEARNED)
        before = path.read_bytes()
        path.chmod(0o000)
        os.chmod(f"{path}.lock", 0o666)
        text = _load_as_other_user(path)
        path.chmod(0o600)
        assert text == f"StoreError: {path}: permission denied: the ECU must read and write its store; " \
                       "the file is left as it is", text
        assert path.read_bytes() == before and sorted(p.name for p in d.iterdir()) == ["ecu.db", "ecu.db.lock"]
    finally:
        shutil.rmtree(d)


def test_a_symlinked_store_is_refused(tmp_path):
    real = tmp_path / "real.db"
    with Store(real) as s:
        s.record({"start_id": 1, "params_accepted": True, "reasons": []}, LEARNED)
    link = tmp_path / "link.db"
    link.symlink_to(real)
    with pytest.raises(StoreError, match=rf"{link}: a symbolic link; the store is never followed"):
        Store(link).load()
    p = subprocess.run([sys.executable, "-m", "ecu", "-i", "virtual", "--store", str(link)],
                       capture_output=True, text=True, env=ENV, timeout=60)
    assert p.returncode == 2 and p.stderr.strip().startswith(f"error: {link}: a symbolic link") \
        and len(p.stderr.strip().splitlines()) == 1, p.stderr
    assert link.is_symlink() and read_store(real)["learned"] == LEARNED      # neither replaced


# ---- the JSON store of earlier versions -----------------------------------------------------------

def _json_store(path: Path) -> bytes:
    entry = lambda sid, t, ok, keq: {"time": t, "start_id": sid, "t_start": 1.0, "t_end": 2.5,
                                     "params_accepted": ok, "reasons": [] if ok else ["learning rejected: x"],
                                     **{**LEARNED, "keq": keq}, "std_errors": {"keq": 3.0}}
    data = {"version": 1, "learned": {**LEARNED, "keq": 1590.0},
            "history": [entry(1, 100.0, True, 1580.0), entry(1, 200.0, False, 1700.0), entry(2, 300.0, True, 1590.0)]}
    raw = json.dumps(data, indent=1).encode()
    path.write_bytes(raw)
    return raw


def test_a_json_store_is_imported_and_kept(tmp_path, two_starts):
    path = tmp_path / "learned.json"
    raw = _json_store(path)
    with Store(path) as s:
        assert s.learned == {**LEARNED, "keq": 1590.0}
        assert s.migrated_to.name.startswith("learned.json.json-migrated-20") and s.migrated_to.read_bytes() == raw
        assert s.migrated_starts == 3 and s.last_start_id == 3
        rows = s.starts()
        # the JSON store's ids repeated ([1, 1, 2]): renumbered, the old ones kept in the report
        assert [(r["start_id"], r["status"], r["report"]["json_start_id"]) for r in rows] == \
               [(1, "accepted", 1), (2, "rejected", 1), (3, "accepted", 2)]
        assert [r["time"] for r in rows] == [100.0, 200.0, 300.0] and rows[1]["keq"] == 1700.0
        assert rows[0]["report"]["std_errors"] == {"keq": 3.0}
        events, _, _ = _life(two_starts, s)        # the ECU goes on after the imported ids
    assert [e["start_id"] for e in events if e["event"] == "report"] == [4, 5]
    assert path.read_bytes()[:16] == b"SQLite format 3\x00"
    assert read_store(path)["meta"]["imported_from"] == str(path)
    with Store(path) as s:          # imported once
        assert s.migrated_to is None and len(s.starts()) == 5


def test_a_json_store_whose_learned_set_is_not_in_its_history_keeps_it(tmp_path):
    path = tmp_path / "learned.json"
    path.write_text(json.dumps({"version": 1, "learned": LEARNED, "history": []}))
    with Store(path) as s:
        assert s.learned == LEARNED
        [row] = s.starts()
        assert row["status"] == "accepted" and row["reasons"] == ["imported from the JSON store"]


def test_an_import_killed_half_way_is_done_again(tmp_path):
    """What a killed import leaves (the SQLite file being built, a kept copy): the JSON is still at
    the path, and the next start imports it."""
    path = tmp_path / "learned.json"
    raw = _json_store(path)
    (tmp_path / ".learned.json.importing").write_bytes(b"half")
    os.link(path, tmp_path / "learned.json.json-migrated-20260101T000000Z")
    with Store(path) as s:
        assert len(s.starts()) == 3 and s.migrated_to.read_bytes() == raw
    assert not (tmp_path / ".learned.json.importing").exists()


# ---- python -m ecu.store ------------------------------------------------------------------------

def _cli(*args):
    return subprocess.run([sys.executable, "-m", "ecu.store", *args], capture_output=True, text=True,
                          env=ENV, timeout=60)


def test_dump_and_export(tmp_path):
    path = _db(tmp_path)
    with Store(path) as s:
        s.record({"start_id": 1, "params_accepted": True, "reasons": [], **LEARNED}, LEARNED)
        s.record_aborted(2, 3.5, "engine stalled at 40 rpm")
        s.record({"start_id": 3, "params_accepted": False, "reasons": ["learning rejected: i off"],
                  **{**LEARNED, "gear_ratio": 2.2}}, None)
        dumped = _cli("dump", str(path))           # while the store is open (WAL: readers go on)
    assert dumped.returncode == 0, dumped.stderr
    lines = dumped.stdout.splitlines()
    assert lines[0] == f"store {path}: 3 starts (1 accepted, 1 rejected, 1 aborted), last start id 3"
    assert lines[1] == "learned (start 1): keq 1585, gear_ratio 2.1, inertia_isg 0.0876, inertia_ice 0.38"
    assert lines[-1].split()[:3] == ["3", lines[-1].split()[1], lines[-1].split()[2]] and "rejected" in lines[-1]
    assert "engine stalled at 40 rpm" in lines[-2] and "learning rejected: i off" in lines[-1]
    p = _cli("export", str(path), "--format", "csv")
    rows = list(csv.DictReader(io.StringIO(p.stdout)))
    assert p.returncode == 0 and [(r["start_id"], r["status"]) for r in rows] == \
        [("1", "accepted"), ("2", "aborted"), ("3", "rejected")]
    assert float(rows[2]["gear_ratio"]) == 2.2 and json.loads(rows[1]["reasons"]) == ["engine stalled at 40 rpm"]
    out = tmp_path / "out.json"
    p = _cli("export", str(path), "--format", "json", "-o", str(out))
    data = json.loads(out.read_text())
    assert p.returncode == 0 and p.stdout == "" and data["learned"] == LEARNED
    assert [r["report"]["start_id"] for r in data["starts"]] == [1, 2, 3]
    assert sorted(x.name for x in tmp_path.iterdir()) == ["ecu.db", "ecu.db.lock", "out.json"]   # no -wal left


@pytest.mark.parametrize("args,message", [
    (("dump", "{missing}"), "{missing}: no such file"),
    (("dump", "{json}"), "{json}: not an SQLite ECU store (a JSON store of an earlier version"),
    (("export", "{other}", "--format", "csv"), "{other}: an SQLite database, but not an ECU store"),
    (("dump", "{dir}"), "{dir}: a directory, not a regular file"),
])
def test_the_cli_says_what_is_wrong_in_one_line(tmp_path, args, message):
    names = {"missing": tmp_path / "nope.db", "json": tmp_path / "old.json", "other": tmp_path / "other.db",
             "dir": tmp_path}
    _json_store(names["json"])
    sqlite3.connect(names["other"]).execute("CREATE TABLE t (x)").connection.close()
    p = _cli(*(a.format(**names) for a in args))
    err = p.stderr.strip().splitlines()
    assert p.returncode == 2 and len(err) == 1 and err[0].startswith("error: " + message.format(**names)), p.stderr


def test_the_cli_help_and_usage_errors():
    p = _cli("-h")
    assert p.returncode == 0 and "dump" in p.stdout and "export" in p.stdout
    p = _cli("export", "x.db", "--format", "xml")
    assert p.returncode == 2 and "error: argument --format: invalid choice" in p.stderr


def test_the_ecu_imports_a_json_store_and_says_so(tmp_path):
    path = tmp_path / "learned.json"
    raw = _json_store(path)
    (migrated, ready), status = _first_events("--store", str(path))
    assert migrated["event"] == "store_migrated" and migrated["starts"] == 3, migrated
    assert Path(migrated["json_kept_as"]).read_bytes() == raw
    assert ready["event"] == "ready" and ready["from_store"] is True and ready["model"]["keq"] == 1590.0
    assert status == 0 and read_store(path)["last_start_id"] == 3
