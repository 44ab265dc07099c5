"""The optional extras (pyproject [mf4], [parquet]): MF4 logs written by the plant and read by
tools.analyze / tools.decode, parquet output of tools.decode; and the one `error:` line, exit 2,
where the package is missing (simulated by blocking its import, so these run either way)."""
import csv
import json
import math
import subprocess
import sys

import numpy as np
import pytest

import dbc
from tools.decode import decode_arrays

from test_analyze import ENV, ROOT, SHORT

BLOCK = ("import runpy, sys\n"
         "for name in sys.argv[2].split(','):\n"
         "    sys.modules[name] = None          # as on a machine without the package\n"
         "module, sys.argv = sys.argv[1], [sys.argv[1]] + sys.argv[3:]\n"
         "runpy.run_module(module, run_name='__main__', alter_sys=True)\n")


def run(module, *args, without=()):
    cmd = [sys.executable, "-c", BLOCK, module, ",".join(without) or "_none_", *map(str, args)] if without \
        else [sys.executable, "-m", module, *map(str, args)]
    return subprocess.run(cmd, cwd=ROOT, env=ENV, capture_output=True, text=True, timeout=120)


def assert_one_error_line(r, needle):
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2, r.stderr
    assert "Traceback" not in r.stderr and lines[-1].startswith("error: ") and needle in lines[-1], r.stderr
    assert sum(line.startswith("error: ") for line in lines) == 1


def analyze_json(path, tmp_path):
    out = tmp_path / (path.name + ".json")
    r = run("tools.analyze", path, "--json", out, "-q")
    assert r.returncode == 0, r.stderr
    return json.loads(out.read_text())


def numbers(start):
    return {k: v for k, v in start.items() if k not in ("analysis_ms", "source")}


# ---- MF4 (asammdf) --------------------------------------------------------------------------
@pytest.fixture(scope="module")
def logs(tmp_path_factory):
    pytest.importorskip("asammdf")
    d = tmp_path_factory.mktemp("mf4")
    for name in ("x.log", "x.mf4"):
        r = run("plant", "--log", d / name, "--starts", "2", *SHORT)
        assert r.returncode == 0, r.stderr
    return d / "x.log", d / "x.mf4"


def test_plant_mf4_analyses_as_the_candump_log(logs, tmp_path):
    log, mf4 = logs
    a, b = analyze_json(log, tmp_path), analyze_json(mf4, tmp_path)
    assert len(a["starts"]) == 2
    # python-can's MF4 writer stores a time as an offset from the file's (epoch) start time and the
    # reader adds it back: a simulated time (s from 0) returns within a float64 ulp of an epoch
    # (2.4e-7 s; measured 1e-7 on t_start/t_end); every estimate is identical
    for x, y in zip(a["starts"], b["starts"]):
        for k in ("t_start", "t_end"):
            assert abs(x.pop(k) - y.pop(k)) < 1e-6
    assert [numbers(s) for s in b["starts"]] == [numbers(s) for s in a["starts"]]
    assert b["frames"] == a["frames"]


def test_decode_mf4_equals_the_candump_log(logs):
    log, mf4 = logs
    a, b = decode_arrays(log, dbc.load()), decode_arrays(mf4, dbc.load())
    assert set(a) == set(b) == {"EngineData", "IsgData", "PlantTruth"}
    for name in a:
        assert list(a[name]) == list(b[name])
        for col in a[name]:
            if col == "timestamp":       # within a float64 ulp of an epoch, see above
                np.testing.assert_allclose(b[name][col], a[name][col], rtol=0, atol=1e-6)
            else:
                assert np.array_equal(a[name][col], b[name][col]), (name, col)


@pytest.mark.parametrize("module", ["plant", "tools.analyze", "tools.decode"])
def test_mf4_without_asammdf_is_one_error_line(module, tmp_path):
    mf4 = tmp_path / "x.mf4"
    if module == "plant":
        r = run("plant", "--log", mf4, "--starts", "1", without=("asammdf",))
        assert r.stdout == ""
        assert_one_error_line(r, "cannot write")
        return
    mf4.write_bytes(b"MDF     4.10    " + bytes(64))
    args = [mf4] + (["--dbc", dbc.DBC_PATH, "--out", tmp_path / "o"] if module == "tools.decode" else [])
    r = run(module, *args, without=("asammdf",))
    assert_one_error_line(r, "needs asammdf")


# ---- parquet (pyarrow) ----------------------------------------------------------------------
def test_decode_parquet_equals_the_csv(tmp_path):
    pq = pytest.importorskip("pyarrow.parquet")
    log = tmp_path / "p.log"
    assert run("plant", "--log", log, "--starts", "1", *SHORT).returncode == 0
    for fmt in ("csv", "parquet"):
        r = run("tools.decode", log, "--dbc", dbc.DBC_PATH, "--out", tmp_path / fmt, "--format", fmt, "-q")
        assert r.returncode == 0, r.stderr
    names = sorted(p.stem for p in (tmp_path / "csv").glob("*.csv"))
    assert names == sorted(p.stem for p in (tmp_path / "parquet").glob("*.parquet")) and names
    for name in names:
        with open(tmp_path / "csv" / f"{name}.csv", newline="") as f:
            rows = list(csv.reader(f))
        table = pq.read_table(tmp_path / "parquet" / f"{name}.parquet").to_pydict()
        assert list(table) == rows[0]
        for j, col in enumerate(rows[0]):
            want = [float(r[j]) if r[j] else None for r in rows[1:]]
            got = [None if v is None else float(v) for v in table[col]]
            assert got == want, (name, col)


def test_parquet_without_pyarrow_is_one_error_line(tmp_path):
    log = tmp_path / "p.log"
    log.write_text("(1.000000) vcan0 100#0000000000000000\n")
    r = run("tools.decode", log, "--dbc", dbc.DBC_PATH, "--out", tmp_path / "o", "--format", "parquet",
            without=("pyarrow",))
    assert_one_error_line(r, "pip install pyarrow")


def test_the_test_install_has_the_extras():
    """make test installs .[test,mf4,parquet,auth,fleet] (Makefile), so CI runs the tests above,
    tests/test_secoc.py and the Dask half of tests/test_fleet.py."""
    text = (ROOT / "Makefile").read_text()
    assert "[test,mf4,parquet,auth,fleet]" in text
