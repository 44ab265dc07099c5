"""python -m tools.fleet: discovery, manifest, error rows, cache, table = tools.analyze's JSON,
process pool = Dask LocalCluster, CSV and Parquet.

A small fleet of plant logs (two vehicles, 2 starts a log, made in this process) shared by the
module; tests that change files work on a copy.
"""
from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import shutil
import sys
from pathlib import Path

import can
import cantools
import pytest

import dbc
from dbc.errors import UsageError
from tools.fleet import discover as fd
from tools.fleet.runner import run_fleet
from tools.fleet.table import VARYING, complete, read_table, write_table
from oem_support import OEM_DBC

SHORT = ["--starts", "2", "--idle", "0.3", "--initial-rest", "0.2", "--speed-noise-rpm", "0.5"]


def write_plant_log(path: Path, seed: int) -> Path:
    """python -m plant --log PATH in this process (noise seeded: every log differs)."""
    from plant.__main__ import main as plant_main
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(os.devnull, "w") as null, contextlib.redirect_stdout(null):
        assert plant_main(["--log", str(path), *SHORT, "--seed", str(seed)]) == 0
    return path


def fleet_main(*argv) -> int:
    from tools.fleet.__main__ import main
    return main([*argv, "-q"])


@pytest.fixture(scope="module")
def fleet(tmp_path_factory):
    """DIR/veh_a/{day1,day2}.log, DIR/veh_b/day1.log, DIR/veh_b/broken.log.gz (not gzip)."""
    root = tmp_path_factory.mktemp("fleet")
    for i, rel in enumerate(("veh_a/day1.log", "veh_a/day2.log", "veh_b/day1.log")):
        write_plant_log(root / rel, seed=i + 1)
    (root / "veh_b" / "broken.log.gz").write_bytes(b"this is not gzip")
    (root / "veh_b" / ".hidden.log").write_text("(0.0) can0 100#00\n")
    (root / "veh_b" / "notes.txt").write_text("not a log")
    return root


@pytest.fixture(scope="module")
def executor():
    """One warm process pool of 2 for the tests that call run_fleet (a pool's start-up is ~1 s)."""
    from tools.fleet.engines import pool
    with pool(2) as ex:
        yield ex


@pytest.fixture(scope="module")
def first(fleet, tmp_path_factory):
    """The CLI on the fleet, process pool of 2: (table path, its rows)."""
    out = tmp_path_factory.mktemp("out") / "starts.parquet"
    assert fleet_main(str(fleet), "--out", str(out), "--workers", "2") == 0
    return out, read_table(out)


def test_discovery_finds_every_log_and_names_the_vehicle_by_its_folder(fleet, tmp_path):
    entries = fd.discover(fleet, fd.AnalysisOptions())
    assert [(e.vehicle, e.source) for e in entries] == [
        ("veh_a", "veh_a/day1.log"), ("veh_a", "veh_a/day2.log"),
        ("veh_b", "veh_b/broken.log.gz"), ("veh_b", "veh_b/day1.log")]
    assert fd.discover(fleet / "veh_a", fd.AnalysisOptions())[0].vehicle == "veh_a"   # a log in DIR: DIR's name
    skip = fd.discover(fleet, fd.AnalysisOptions(), skip=[fleet / "veh_a" / "day2.log"])
    assert "veh_a/day2.log" not in [e.source for e in skip]


def test_a_broken_log_is_its_row_with_the_error_and_the_others_are_analysed(first):
    _, rows = first
    by_source = {}
    for r in rows:
        by_source.setdefault(r["source"], []).append(r)
    assert sorted(by_source) == ["veh_a/day1.log", "veh_a/day2.log", "veh_b/broken.log.gz", "veh_b/day1.log"]
    (broken,) = by_source["veh_b/broken.log.gz"]
    assert broken["vehicle"] == "veh_b" and "gzip" in broken["error"].lower() and broken["start_id"] is None
    for src in ("veh_a/day1.log", "veh_a/day2.log", "veh_b/day1.log"):
        assert [r["start_id"] for r in by_source[src]] == [1, 2]
        assert all(r["error"] is None and r["params_accepted"] and r["keq"] > 0 for r in by_source[src])
    order = [(r["vehicle"], r["source"], r["t_start"] if r["t_start"] is not None else -1) for r in rows]
    assert order == sorted(order)


def test_the_table_rows_are_tools_analyze_json_for_the_same_log(fleet, first):
    """Every key of the --json start entry is a column: scalars equal, objects as parent.key,
    lists as their JSON; vehicle and source are the fleet's, analysis_ms is a CPU time."""
    from tools.analyze import analyze_logs
    _, rows = first
    expected = analyze_logs([fleet / "veh_a" / "day2.log"]).to_dict()["starts"]
    got = [r for r in rows if r["source"] == "veh_a/day2.log"]
    assert len(got) == len(expected) == 2
    for row, entry in zip(got, expected):
        names = {"vehicle", "source", "error", "log_warnings", "tool_version"}
        for key, value in entry.items():
            if key in ("source", *VARYING):
                continue
            if isinstance(value, dict):
                for sub, v in value.items():
                    name = f"{key}.{sub}"
                    names.add(name)
                    assert (json.loads(row[name]) if isinstance(v, list) else row[name]) == v, name
            else:
                names.add(key)
                assert (json.loads(row[key]) if isinstance(value, list) else row[key]) == value, key
        assert set(row) == names | set(VARYING)
        assert row["tool_version"].startswith("0.1.0+src.")


def test_a_rerun_analyses_nothing_and_a_changed_file_again(fleet, tmp_path, executor):
    root = tmp_path / "fleet"
    shutil.copytree(fleet, root)
    entries = fd.discover(root, fd.AnalysisOptions())
    cache = tmp_path / "c.sqlite"
    run1 = run_fleet(entries, cache, executor=executor)
    assert (run1.analysed, run1.cached, run1.starts, run1.errors) == (4, 0, 6, 1)
    again = run_fleet(entries, cache, executor=executor)
    assert (again.analysed, again.cached) == (0, 4) and again.rows == run1.rows   # analysis_ms too: cached
    os.utime(root / "veh_a" / "day1.log")                       # touched, the same bytes: hashed, not analysed
    assert run_fleet(entries, cache).analysed == 0
    write_plant_log(root / "veh_b" / "day1.log", seed=7)        # new content
    changed = run_fleet(entries, cache, executor=executor)
    assert (changed.analysed, changed.cached) == (1, 3)
    old = [r["keq"] for r in run1.rows if r["source"] == "veh_b/day1.log"]
    assert [r["keq"] for r in changed.rows if r["source"] == "veh_b/day1.log"] != old
    other = dataclasses.replace(entries[0].options, vpo=12)    # other options: another key
    assert run_fleet([dataclasses.replace(entries[0], options=other)], cache, executor=executor).analysed == 1


def test_a_rerun_with_nothing_new_leaves_the_table_as_written(fleet, tmp_path, capsys):
    """The table is rewritten only when its rows would change (a log, a vehicle, the code) or
    when the file is not the one written (removed, edited)."""
    from tools.fleet.__main__ import main
    root, out, cache = tmp_path / "fleet", tmp_path / "t.parquet", tmp_path / "c.sqlite"
    shutil.copytree(fleet, root)
    argv = [str(root), "--out", str(out), "--cache", str(cache), "--workers", "1"]
    assert main(argv) == 0
    written = out.stat()
    assert main(argv) == 0
    assert out.stat().st_mtime_ns == written.st_mtime_ns and out.stat().st_ino == written.st_ino
    assert capsys.readouterr().err.strip().splitlines()[-1].endswith(f"-> {out} (up to date)")
    out.write_bytes(out.read_bytes()[:-1])                      # not the table written: written again
    assert main(argv) == 0 and "(up to date)" not in capsys.readouterr().err
    full = read_table(out)
    shutil.move(root / "veh_b" / "day1.log", root / "veh_c.log")   # another vehicle and source
    assert main(argv) == 0 and "(up to date)" not in capsys.readouterr().err
    moved = read_table(out)
    assert sorted(r["source"] for r in moved) != sorted(r["source"] for r in full) and len(moved) == len(full)
    assert main(argv) == 0 and capsys.readouterr().err.strip().endswith("(up to date)")


OEM_MAP = ("engine_speed=EMS_Engine.EMS_EngSpd;motor_speed=MCU_Status.MCU_Spd;"
           "motor_torque=MCU_Status.MCU_TrqAct;fuel_injection=EMS_Engine.EMS_FuelInj")


def oem_log(src: Path, dst: Path, dbc_path: Path) -> Path:
    """The plant log re-encoded with the OEM DBC (the truth frames left as they are)."""
    from tools.logio.readers import iter_can_messages
    ours, oem = dbc.load(), cantools.database.load_file(str(dbc_path))
    eng, mcu = oem.get_message_by_name("EMS_Engine"), oem.get_message_by_name("MCU_Status")
    dst.parent.mkdir(parents=True, exist_ok=True)
    with can.Logger(str(dst)) as log:
        for m in iter_can_messages([src]):
            v = ours.decode_message(m.arbitration_id, m.data, decode_choices=False)
            if m.arbitration_id == 0x100:
                m = can.Message(timestamp=m.timestamp, arbitration_id=eng.frame_id, is_extended_id=False,
                                data=eng.encode({"EMS_EngSpd": v["EngineSpeed"], "EMS_FuelInj": v["FuelInjection"]}))
            elif m.arbitration_id == 0x101:
                m = can.Message(timestamp=m.timestamp, arbitration_id=mcu.frame_id, is_extended_id=False,
                                data=mcu.encode({"MCU_TrqAct": v["IsgTorque"], "MCU_Spd": v["IsgSpeed"]}))
            log.on_message_received(m)
    return dst


def test_a_manifest_mixes_dbcs_with_their_maps(fleet, tmp_path, executor):
    from ecu.model import DrivetrainModel
    (tmp_path / "oem.dbc").write_text(OEM_DBC.format(engine_ms=10))
    oem_log(fleet / "veh_a" / "day1.log", tmp_path / "logs" / "oem_day1.log", tmp_path / "oem.dbc")
    (tmp_path / "nominal.json").write_text(json.dumps(DrivetrainModel().as_dict()))
    shutil.copy(fleet / "veh_a" / "day1.log", tmp_path / "logs" / "ours_day1.log")
    manifest = tmp_path / "fleet.csv"
    manifest.write_text("path,vehicle,dbc,map,sampling,params\n"
                        "logs/ours_day1.log,car-1,,,,\n"
                        f'logs/oem_day1.log,car-2,oem.dbc,"{OEM_MAP}",motor_torque=mean,nominal.json\n')
    entries = fd.read_manifest(manifest, fd.AnalysisOptions())
    assert [(e.vehicle, e.source, e.options.dbc is None) for e in entries] == [
        ("car-2", "logs/oem_day1.log", False), ("car-1", "logs/ours_day1.log", True)]
    rows = run_fleet(entries, None, executor=executor).rows
    ours = [r for r in rows if r["vehicle"] == "car-1"]
    oem = [r for r in rows if r["vehicle"] == "car-2"]
    assert len(ours) == len(oem) == 2 and all(r["error"] is None for r in rows)
    for a, b in zip(ours, oem):     # the same frames through two DBCs (0.25 rpm vs 0.125 rpm resolution)
        assert b["keq"] == pytest.approx(a["keq"], rel=0.02)
        assert b["natural_frequency_hz"] == pytest.approx(a["natural_frequency_hz"], rel=0.005)


@pytest.mark.parametrize("text, says", [
    ("vehicle\nveh_a/day1.log\n", "missing path"),
    ("path,vehicle,colour\nveh_a/day1.log,a,red\n", "unknown column colour"),
    ("path,vehicle\nveh_a/day1.log,\n", "line 2: path and vehicle must not be empty"),
    ("path,vehicle\nveh_a/nope.log,a\n", "line 2: veh_a/nope.log: no such file"),
    ("path,vehicle,map\nveh_a/day1.log,a,speed=X.Y\n", "line 2: map 'speed=X.Y': unknown role"),
    ("path,vehicle\nveh_a/day1.log,a\nveh_a,b\n", "line 3: veh_a/day1.log is listed already (line 2)"),
])
def test_a_bad_manifest_is_one_error_line_naming_it(fleet, tmp_path, text, says):
    (tmp_path / "veh_a").symlink_to(fleet / "veh_a")
    manifest = tmp_path / "m.csv"
    manifest.write_text(text)
    with pytest.raises(UsageError) as info:
        fd.read_manifest(manifest, fd.AnalysisOptions())
    assert says in str(info.value)


def test_the_cli_says_bad_input_on_one_line(fleet, tmp_path, capsys, monkeypatch):
    manifest = tmp_path / "m.csv"
    manifest.write_text("path,vehicle\nnope.log,a\n")
    for argv in (["--manifest", str(manifest), "--out", str(tmp_path / "t.parquet")],
                 [str(fleet), "--out", str(tmp_path / "t.xlsx")],
                 [str(fleet), "--out", str(tmp_path / "t.csv"), "--map", "engine_speed=No.Such"]):
        assert fleet_main(*argv) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("error: "), err
    monkeypatch.setitem(sys.modules, "distributed", None)          # dask not installed
    monkeypatch.setitem(sys.modules, "tools.fleet.trend", None)    # the report module missing
    for flag, says in ((["--dask", "local"], "pip install -e '.[fleet]'"), (["--report", str(tmp_path)], "--report")):
        assert fleet_main(str(fleet), "--out", str(tmp_path / "t.csv"), *flag) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and says in err[0], err


@pytest.fixture(scope="module")
def dask_client():
    """A LocalCluster of 2 (as tools.fleet makes it) whose scheduler gives each worker one task
    at a time and calls a task bad at its worker's first death (the death test: no other task
    dies beside the one that kills its worker)."""
    pytest.importorskip("distributed", reason="dask.distributed not installed (the fleet extra)")
    import dask
    import distributed
    from tools.fleet.engines import local_cluster
    with dask.config.set({"distributed.scheduler.worker-saturation": 1.0, "distributed.scheduler.allowed-failures": 0}):
        with local_cluster(2) as cluster, distributed.Client(cluster) as client:
            yield client


def without_varying(rows):
    return [{k: v for k, v in r.items() if k not in VARYING} for r in complete(rows)[1]]


def test_process_pool_and_dask_local_cluster_give_the_same_table(fleet, first, dask_client):
    entries = fd.discover(fleet, fd.AnalysisOptions())
    assert without_varying(run_fleet(entries, None, "dask", client=dask_client).rows) == without_varying(first[1])


def test_the_local_cluster_pins_blas_and_keeps_glibc_malloc_trimming(dask_client):
    env = lambda: {k: os.environ.get(k) for k in ("OPENBLAS_NUM_THREADS", "MALLOC_TRIM_THRESHOLD_")}
    pinned = os.environ.get("OPENBLAS_NUM_THREADS", "1")         # the nanny's pin, unless set already
    assert list(dask_client.run(env).values()) == [{"OPENBLAS_NUM_THREADS": pinned, "MALLOC_TRIM_THRESHOLD_": None}] * 2


def test_batches_cover_the_tasks_in_order_four_a_worker_at_most_one_log_apart():
    from tools.fleet.engines import batches
    assert [len(b) for b in batches(100, 2)] == [12, 13] * 4
    assert [len(b) for b in batches(10, 2)] == [1, 1, 1, 2, 1, 1, 1, 2] and batches(3, 2) == [[0], [1], [2]]
    assert batches(7, 2, size=3) == [[0, 1, 2], [3, 4, 5], [6]] and batches(0, 2) == []
    assert [i for b in batches(1000, 16) for i in b] == list(range(1000))


@pytest.mark.parametrize("engine", ["pool", "dask"])
def test_in_one_batch_a_corrupt_or_unreadable_log_is_that_logs_error_only(fleet, first, executor, dask_client,
                                                                          tmp_path, engine):
    from tools.fleet import engines
    entries = fd.discover(fleet, fd.AnalysisOptions())           # broken.log.gz third of four
    kw = dict(executor=executor) if engine == "pool" else dict(client=dask_client)
    run = run_fleet(entries, None, engine, batch_size=len(entries), **kw)
    assert without_varying(run.rows) == without_varying(first[1])
    good, options = str(fleet / "veh_a" / "day1.log"), fd.AnalysisOptions()
    tasks = [(good, options), (str(tmp_path / "gone.log"), options), (good, options)]
    stream = (engines.pool_results(tasks, executor=executor, batch_size=3) if engine == "pool"
              else engines.dask_results(tasks, client=dask_client, batch_size=3))
    results = dict(stream)
    assert sorted(results) == [0, 1, 2]
    assert "gone.log" in results[1]["error"] and not results[1]["starts"]
    assert [len(results[i]["starts"]) for i in (0, 2)] == [2, 2] and results[0]["error"] is None


def analyse_or_die(tasks):
    """tools.fleet.engines.analyse_batch, but its worker dies on a batch holding broken.log.gz."""
    from tools.fleet.engines import analyse_batch
    if any(path.endswith("broken.log.gz") for path, _ in tasks):
        os._exit(3)
    return analyse_batch(tasks)


@pytest.mark.parametrize("engine", ["pool", "dask"])
def test_a_batch_whose_worker_died_is_retried_log_by_log(fleet, first, dask_client, monkeypatch, engine):
    from tools.fleet import engines
    monkeypatch.setattr(engines, "analyse_batch", analyse_or_die)
    entries = fd.discover(fleet, fd.AnalysisOptions())
    kw = dict(workers=2) if engine == "pool" else dict(client=dask_client)   # the pool: its own, it breaks
    rows = run_fleet(entries, None, engine, batch_size=len(entries), **kw).rows
    (broken,) = [r for r in rows if r["source"] == "veh_b/broken.log.gz"]
    assert broken["error"].startswith("worker failed: ") and broken.get("start_id") is None
    others = lambda rs: [r for r in without_varying(rs) if r["source"] != "veh_b/broken.log.gz"]
    assert others(rows) == others(first[1]) and len(others(rows)) == 6


def test_without_pyarrow_a_parquet_table_is_written_as_csv_and_said(first, tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "pyarrow", None)
    written = write_table(first[1], tmp_path / "t.parquet")
    assert written == tmp_path / "t.csv" and not (tmp_path / "t.parquet").exists()
    assert "pyarrow is not installed: writing CSV" in capsys.readouterr().err
    assert read_table(written) == complete(first[1])[1]


def test_a_log_gone_after_discovery_is_its_error_row(fleet, tmp_path):
    entries = fd.discover(fleet, fd.AnalysisOptions())
    gone = dataclasses.replace(entries[0], path=tmp_path / "vanished.log")
    run = run_fleet([gone], None)
    assert run.analysed == 0 and [r["error"] for r in run.rows] == [f"{gone.path}: cannot read: No such file or directory"]


def test_csv_and_parquet_hold_the_same_table(first, tmp_path):
    pa_csv = pytest.importorskip("pyarrow.csv")
    _, rows = first
    cols, full = complete(rows)
    csv_path = write_table(rows, tmp_path / "t.csv")
    assert read_table(csv_path) == full
    arrow = pa_csv.read_csv(csv_path).to_pylist()          # another reader of the same file
    assert [r["keq"] for r in arrow] == [r["keq"] for r in full] and list(arrow[0]) == cols
    assert read_table(write_table(rows, tmp_path / "t.parquet")) == full
