"""Reliability and security off the bus: the store under SIGKILL (100 rounds), bad store,
parameter, DBC and configuration files (a clear error naming the file), safe parsing.

The bus faults are in tests/test_reliability.py.
"""
from __future__ import annotations

import ast
import json
import math
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

import dbc
from tools.rig.procs import Proc, socket_ports

ROOT = Path(__file__).resolve().parents[1]
CORPUS = ROOT.parent / "shared" / "corpus"
ENV = {**os.environ, "PYTHONPATH": str(ROOT)}


# ---- the store under SIGKILL, 100 rounds --------------------------------------------------------

def test_store_survives_sigkill_mid_write_100_rounds(tmp_path):
    """A writer (a forked child) records starts into a 20,000-row store and is SIGKILLed at a
    random moment, 100 times.  After each kill the killed writer's WAL file is there (what a
    write leaves until the store is closed), the store loads and holds the last start whose
    write completed (or the one being committed), never less, and closing it removes the WAL."""
    from ecu.store import Store

    path = tmp_path / "store.db"
    wal = tmp_path / "store.db-wal"
    seed = Store(path)
    seed.load()
    seed.append_rows([(i, 0.0, "rejected", 0, json.dumps(["x" * 200]), None, None, None, None, "{}")
                      for i in range(1, 20_000)])
    seed.record({"start_id": 20_000, "params_accepted": True, "reasons": []}, LEARNED)
    seed.close()
    rng = random.Random(11)
    next_id, mid_write = 20_001, 0
    for _ in range(100):
        r, w = os.pipe()
        pid = os.fork()
        if pid == 0:                                   # the writer
            os.close(r)
            try:
                s = Store(path)
                s.load()
                os.write(w, b"r\n")                    # open: the kills fall among the writes
                k = next_id
                while True:
                    os.write(w, b"b%d\n" % k)
                    s.record({"start_id": k, "params_accepted": True, "reasons": []},
                             {**LEARNED, "keq": 1000.0 + k % 1000})
                    os.write(w, b"d%d\n" % k)
                    k += 1
            finally:
                os._exit(1)
        os.close(w)
        head = os.read(r, 2)
        time.sleep(rng.uniform(0.0, 0.02))
        os.kill(pid, signal.SIGKILL)
        os.waitpid(pid, 0)
        with os.fdopen(r, "rb") as pipe:
            marks = (head + pipe.read()).split()
        done = [int(m[1:]) for m in marks if m[:1] == b"d"]
        begun = [int(m[1:]) for m in marks if m[:1] == b"b"]
        mid_write += bool(begun) and (not done or begun[-1] > done[-1])
        assert wal.is_file(), "the killed writer left no WAL file: the check below would be vacuous"
        store = Store(path)
        learned = store.load()
        (last,) = store.conn.execute("SELECT MAX(start_id) FROM starts").fetchone()
        (rows,) = store.conn.execute("SELECT COUNT(*) FROM starts").fetchone()
        store.close()
        allowed = {done[-1] if done else next_id - 1} | ({begun[-1]} if begun else set())
        assert last in allowed, (last, begun[-3:], done[-3:])
        assert learned["keq"] == (1000.0 + last % 1000 if last > 20_000 else LEARNED["keq"])
        assert rows == last
        assert (path.stat().st_mode & 0o777) == 0o600
        assert not wal.exists(), "closing the store did not check the WAL in and remove it"
        next_id = last + 1
    print(f"\nstore kill rounds: 100 at 20,000 rows, killed during a write: {mid_write}, "
          f"starts recorded: {next_id - 20_001}")
    assert mid_write >= 30


# ---- the store and the configuration, safely parsed ------------------------------------------------

LEARNED = {"keq": 1585.0, "gear_ratio": 2.1, "inertia_isg": 0.0876, "inertia_ice": 0.38}
BAD_STORES = {
    "not json": b"{ not json",
    "truncated": json.dumps({"version": 1, "learned": LEARNED, "history": []}).encode()[:-9],
    "not utf-8": b"\xff\xfe{}",
    "a list": b"[]",
    "no version": json.dumps({"learned": LEARNED}).encode(),
    "version true": json.dumps({"version": True, "learned": LEARNED}).encode(),
    "string value": json.dumps({"version": 1, "learned": {**LEARNED, "keq": "1585"}}).encode(),
    "NaN": json.dumps({"version": 1, "learned": {**LEARNED, "keq": math.nan}}).encode(),
    "Infinity": json.dumps({"version": 1, "learned": {**LEARNED, "inertia_ice": math.inf}}).encode(),
    "huge": json.dumps({"version": 1, "learned": {**LEARNED, "keq": 1e300}}).encode(),
    "huge int": b'{"version": 1, "learned": {"keq": 1' + b"0" * 400 + b', "gear_ratio": 2.1, '
                b'"inertia_isg": 0.0876, "inertia_ice": 0.38}}',
    "negative": json.dumps({"version": 1, "learned": {**LEARNED, "inertia_isg": -0.1}}).encode(),
    "missing key": json.dumps({"version": 1, "learned": {"keq": 1585.0}}).encode(),
    "extra key": json.dumps({"version": 1, "learned": {**LEARNED, "backlash_angle": 1.0}}).encode(),
    "bool": json.dumps({"version": 1, "learned": {**LEARNED, "gear_ratio": True}}).encode(),
    "history not a list": json.dumps({"version": 1, "learned": None, "history": {}}).encode(),
    "history of numbers": json.dumps({"version": 1, "learned": None, "history": [1, 2]}).encode(),
    "deep nesting": b"[" * 100000 + b"]" * 100000,
}


@pytest.mark.parametrize("case", sorted(BAD_STORES))
def test_bad_store_is_a_clear_store_error(tmp_path, case):
    """A bad (JSON) store: a one-line error naming the file, and the file moved aside, unchanged."""
    from ecu.store import Store, StoreCorrupt

    path = tmp_path / "store.json"
    path.write_bytes(BAD_STORES[case])
    with pytest.raises(StoreCorrupt) as err:
        Store(path).load()
    text = str(err.value)
    assert text.startswith(str(path)) and "\n" not in text and len(text) < 400
    assert err.value.moved_to.read_bytes() == BAD_STORES[case] and not path.exists()


def test_store_size_limit_and_permissions(tmp_path):
    from ecu.store import MAX_STORE_BYTES, Store, StoreError

    big = tmp_path / "big.json"
    big.write_bytes(b'{"version": 1, "history": [' + b'{}, ' * (MAX_STORE_BYTES // 4) + b'{}]}')
    with pytest.raises(StoreError, match="larger than"):     # read no further than the limit
        Store(big).load()
    path = tmp_path / "store.db"
    old = os.umask(0)
    try:
        s = Store(path)
        s.load()
        s.record({"start_id": 1}, LEARNED)
        # owner only, whatever the umask: the database, SQLite's files beside it, the lock
        modes = {p.name: p.stat().st_mode & 0o777 for p in tmp_path.iterdir() if p.name.startswith("store.db")}
        s.close()
    finally:
        os.umask(old)
    assert modes == {"store.db": 0o600, "store.db-wal": 0o600, "store.db-shm": 0o600, "store.db.lock": 0o600}
    with Store(path) as again:
        assert again.learned == LEARNED


def _ecu_until_ready(*args) -> tuple[list[dict], Proc]:
    proc = Proc("ecu", ["ecu", "-i", "virtual", "-c", "reliability", *args])
    try:
        proc.wait_for("ready", 30)
    except Exception:
        proc.stop()
        raise
    return proc.events, proc


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads the process's sockets from /proc")
def test_ecu_with_a_corrupt_store_says_so_and_uses_nominal_parameters(tmp_path):
    """Also: with a bus that needs no socket (virtual) the ECU holds no network socket at all."""
    from ecu.model import DrivetrainModel

    path = tmp_path / "store.json"
    path.write_bytes(BAD_STORES["huge"])
    events, proc = _ecu_until_ready("--store", str(path))
    try:
        ports = socket_ports(proc.popen.pid)
    finally:
        proc.stop()
    assert "Traceback" not in proc.stderr()
    fault = [e for e in events if e["event"] == "fault"]
    assert len(fault) == 1 and str(path) in fault[0]["fault"] and "nominal" in fault[0]["fault"]
    assert Path(fault[0]["moved_to"]).read_bytes() == BAD_STORES["huge"]        # moved aside, kept
    ready = [e for e in events if e["event"] == "ready"][0]
    assert ready["from_store"] is False and ready["model"] == DrivetrainModel().as_dict()
    assert ports == {"tcp_listen": [], "tcp": [], "udp": []}, ports


def _main_error(capsys, main, argv) -> str:
    rc = main(argv)
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2, (rc, err)
    assert len(err) == 1 and err[0].startswith("error: ") and "Traceback" not in err[0], err
    return err[0]


def _bad_config_files(tmp_path):
    files = {
        "not json": (tmp_path / "a.json", b"{ nope"),
        "not toml": (tmp_path / "a.toml", b"keq = = 1"),
        "not utf-8": (tmp_path / "b.json", b"\xff\xfe\x00"),
        "a list": (tmp_path / "c.json", b"[1, 2]"),
        "too big": (tmp_path / "d.json", b" " * (1 << 20) + b"{}"),
        "deep": (tmp_path / "e.json", b"[" * 50000),
    }
    for path, data in files.values():
        path.write_bytes(data)
    return {k: p for k, (p, _) in files.items()} | {"missing": tmp_path / "missing.json", "a directory": tmp_path}


def test_bad_dbc_and_config_files_for_the_ecu(capsys, tmp_path):
    from ecu.__main__ import main

    bus = ["-i", "virtual", "-c", "reliability"]
    invalid = CORPUS / "opendbc" / "test.dbc"
    no_contract = tmp_path / "other.dbc"
    no_contract.write_text(dbc.DBC_PATH.read_text().replace("EngineData", "EngineDatum"))
    if invalid.is_file():
        line = _main_error(capsys, main, [*bus, "--dbc", str(invalid)])
        assert str(invalid) in line and "syntax" in line.lower()
    line = _main_error(capsys, main, [*bus, "--dbc", str(no_contract)])
    assert str(no_contract) in line and "EngineData" in line
    line = _main_error(capsys, main, [*bus, "--dbc", str(tmp_path / "none.dbc")])
    assert "none.dbc" in line and "not found" in line
    wrong = tmp_path / "wrong.json"
    for content, what in (('{"keq": -5}', "keq"), ('{"inertia_ice": "big"}', "inertia_ice"),
                          ('{"keq": NaN}', "keq"), ('{"wheels": 4}', "wheels"), ('{"chain": "rubber"}', "chain")):
        wrong.write_text(content)
        line = _main_error(capsys, main, [*bus, "--params", str(wrong)])
        assert str(wrong) in line and what in line, line
    for case, path in _bad_config_files(tmp_path).items():
        line = _main_error(capsys, main, [*bus, "--params", str(path)])
        assert str(path) in line, (case, line)


def test_bad_parameter_files_for_the_plant(capsys, tmp_path):
    from plant.__main__ import main

    args = ["--log", str(tmp_path / "never.log")]
    wrong = tmp_path / "wrong.json"
    for content, what in (('{"drivetrain": {"J1": -1}}', "J1"), ('{"scenario": {"ramp_time_s": "slow"}}', "ramp_time_s"),
                          ('{"drivetrain": {"J9": 1}}', "J9"), ('{"engine": {}}', "engine"),
                          ('{"drivetrain": {"K23_stage1": 1e400}}', "K23_stage1")):
        wrong.write_text(content)
        line = _main_error(capsys, main, [*args, "--params", str(wrong)])
        assert str(wrong) in line and what in line, line
    for case, path in _bad_config_files(tmp_path).items():
        if case == "deep":
            continue                         # see the next test
        line = _main_error(capsys, main, [*args, "--params", str(path)])
        assert str(path) in line, (case, line)
    assert not (tmp_path / "never.log").exists()


def test_deeply_nested_parameter_file_for_the_plant(capsys, tmp_path):
    from plant.__main__ import main

    path = _bad_config_files(tmp_path)["deep"]
    line = _main_error(capsys, main, ["--log", str(tmp_path / "never.log"), "--params", str(path)])
    assert str(path) in line


@pytest.mark.parametrize("module,args", [
    ("ecu", ["-i", "virtual", "-c", "x", "--dbc", str(CORPUS / "opendbc" / "test.dbc")]),
    ("plant", ["--params", "/nonexistent/params.toml", "--log", "/nonexistent/x.log"]),
    ("tools.inject", ["--in-channel", "a", "--out-channel", "b", "--in-interface", "virtual",
                      "--out-interface", "virtual", "--dbc", "/nonexistent/x.dbc"]),
])
def test_bad_files_as_processes_give_one_error_line(module, args):
    r = subprocess.run([sys.executable, "-m", module, *args], cwd=ROOT, env=ENV, capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 2 and r.stdout == ""
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and "Traceback" not in r.stderr, r.stderr


def test_no_unsafe_parsers_in_the_code():
    """Configuration, store and logs are read with json/tomllib/cantools/python-can only."""
    unsafe_modules = {"pickle", "cPickle", "marshal", "shelve", "yaml", "dill", "jsonpickle"}
    found = []
    for path in sorted(p for pkg in ("dbc", "ecu", "plant", "tools") for p in (ROOT / pkg).rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                found += [f"{path.name}: import {a.name}" for a in node.names if a.name.split(".")[0] in unsafe_modules]
            elif isinstance(node, ast.ImportFrom) and (node.module or "").split(".")[0] in unsafe_modules:
                found.append(f"{path.name}: from {node.module}")
            elif isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and node.func.id in ("eval", "exec"):
                found.append(f"{path.name}:{node.lineno}: {node.func.id}()")
    assert not found, found
