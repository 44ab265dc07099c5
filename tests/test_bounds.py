"""Bounded by construction (issue 17, points 4 and 5): line-less logs, parameter ranges, DBC
cycle times, the ECU's retained reports.  Each test fails on the code before the fix."""
from __future__ import annotations

import contextlib
import io
import os
import subprocess
import sys
from pathlib import Path

import pytest

import dbc
from tools.logio.base import MAX_LINE, MAX_TEXT_LINE, LogError
from tools.logio.readers import LogSource

ROOT = Path(__file__).resolve().parents[1]
TEXT_FORMATS = (".log", ".asc", ".csv", ".trc")
RSS_LIMIT_MB = 200

# The CLI in a child of its own: its peak RSS, and an address-space guard (RLIMIT_DATA 1 GiB)
# so that an unbounded reader fails with MemoryError instead of eating the machine (before the
# fix: 4.1 GiB for a 2 GB .asc/.csv, over 6 GiB for a .trc).  The peak is the child's VmHWM, not
# getrusage's ru_maxrss: Linux keeps that across exec, so it starts at the forking pytest's RSS
# (318.8 MB in the full suite).
CHILD = """
import importlib, resource, sys
resource.setrlimit(resource.RLIMIT_DATA, (1 << 30, 1 << 30))
try:
    rc = importlib.import_module(sys.argv[1]).main(sys.argv[2:])
finally:
    with open("/proc/self/status") as f:
        print("maxrss_kb", next(int(l.split()[1]) for l in f if l.startswith("VmHWM:")))
sys.exit(rc)
"""


def run_cli(module: str, *args: str, timeout: float = 120):
    """(exit code, stderr, peak RSS in MB) of tools.<module>.main(args) in a child process."""
    proc = subprocess.run([sys.executable, "-c", CHILD, module, *args], cwd=ROOT, capture_output=True,
                          text=True, timeout=timeout,
                          env={**os.environ, "PYTHONPATH": str(ROOT), "OPENBLAS_NUM_THREADS": "1"})
    rss = [int(line.split()[1]) for line in proc.stdout.splitlines() if line.startswith("maxrss_kb ")]
    return proc.returncode, proc.stderr, (rss[0] / 1024 if rss else None)


def sparse(path: Path, size: int, head: bytes = b"") -> Path:
    """``head``, then zero bytes up to ``size``: a hole, no disk space."""
    with open(path, "wb") as f:
        f.write(head)
        f.truncate(len(head) + size)
    return path


def one_error_line(err: str, path) -> str:
    lines = [line for line in err.splitlines() if line.strip()]
    assert "Traceback" not in err, err
    errors = [line for line in lines if line.startswith("error:")]
    assert len(errors) == 1, err
    assert str(path) in errors[0]
    return errors[0]


@pytest.mark.parametrize("cli", ["tools.analyze", "tools.decode"])
@pytest.mark.parametrize("ext", TEXT_FORMATS)
def test_line_less_2gb_log_is_refused_in_bounded_memory(tmp_path, cli, ext):
    path = sparse(tmp_path / f"big{ext}", 2 << 30)
    extra = ["-q"] if cli == "tools.analyze" else ["--dbc", str(dbc.DBC_PATH), "--out", str(tmp_path / "out"), "-q"]
    rc, err, rss_mb = run_cli(cli, str(path), *extra)
    line = one_error_line(err, path)
    assert rc == 2, err
    assert "line" in line and ("longer than" in line or "no line end" in line), line
    assert rss_mb is not None and rss_mb < RSS_LIMIT_MB, f"peak RSS {rss_mb} MB"


def write_plant_log(path: Path, *args: str) -> None:
    """python -m plant --log PATH ARGS in this process, its JSON lines discarded."""
    from plant.__main__ import main as plant_main

    with open(os.devnull, "w") as null, contextlib.redirect_stdout(null):
        assert plant_main(["--log", str(path), *args]) == 0


def plant_log(tmp_path: Path, ext: str) -> tuple[Path, int]:
    path = tmp_path / f"plant{ext}"
    write_plant_log(path, "--starts", "1", "--idle", "0.2")
    n = sum(len(c) for c in LogSource([path]))
    assert n > 500
    return path, n


@pytest.mark.parametrize("ext", (".asc", ".csv", ".trc"))
def test_frames_before_an_over_long_line_are_kept_and_counted(tmp_path, ext):
    path, n = plant_log(tmp_path, ext)
    sparse(path, 2 << 30, path.read_bytes())          # the log, then a 2 GB line without an end
    source, got = LogSource([path]), 0
    with pytest.raises(LogError) as info:
        for chunk in source:
            got += len(chunk)
    assert got == n and source.counts.read == n
    assert f"longer than {MAX_TEXT_LINE} characters" in str(info.value) and f"{n} frames read" in str(info.value)


def test_candump_over_long_line_after_frames_is_skipped_and_counted(tmp_path):
    path, n = plant_log(tmp_path, ".log")
    sparse(path, 64 << 20, path.read_bytes())         # 64 MiB of zeros: one malformed line
    source = LogSource([path])
    assert sum(len(c) for c in source) == n and source.counts.malformed_lines == 1


def test_candump_first_line_over_the_limit_is_not_candump_text():
    with pytest.raises(LogError, match="no line end"):
        list(LogSource([io.BytesIO(b"x" * (MAX_LINE + 1) + b"\n(1.0) can0 123#01\n")]))
    assert sum(len(c) for c in LogSource([io.BytesIO(b"x" * MAX_LINE + b"\n(1.0) can0 123#01\n")])) == 1


def test_text_reader_line_limit_is_exact(tmp_path):
    path, n = plant_log(tmp_path, ".csv")
    lines = path.read_text().splitlines(keepends=True)
    ok = tmp_path / "ok.csv"
    ok.write_text(lines[0] + "x" * MAX_TEXT_LINE + "\n" + "".join(lines[1:]))
    with pytest.raises(LogError, match="corrupt or unsupported"):      # python-can's own error
        list(LogSource([ok]))
    bad = tmp_path / "bad.csv"
    bad.write_text(lines[0] + "x" * (MAX_TEXT_LINE + 1) + "\n" + "".join(lines[1:]))
    with pytest.raises(LogError, match="line 2 is longer"):
        list(LogSource([bad]))


# ---- parameter ranges --------------------------------------------------------------------

FOREIGN = ROOT.parent / "shared" / "foreign-sim"
HUGE_INT = "9" * 4000                   # a JSON integer beyond any float


def _load_error(load, error, path, text: str, name: str) -> str:
    """Write `text` to `path`, load it: the `error` raised, its message one short line that
    starts with the file and the parameter's name."""
    path.write_text(text)
    with pytest.raises(error) as info:
        load(path)
    msg = str(info.value)
    assert msg.startswith(f"{path}: {name}") and len(msg) < 200, msg
    return msg


@pytest.mark.parametrize("key,text", [
    ("keq", "5e-324"), ("keq", "1e308"), ("keq", HUGE_INT), ("keq", "5"),
    ("gear_ratio", "100"), ("inertia_isg", "1e-9"), ("inertia_ice", "50"), ("backlash_angle", "1.0"),
    ("damper_limit_angle", "3.2"), ("damper_stiffness_stage1", "1e7"), ("damper_damping", "1e6"),
    ("isg_damping", "5"),
])
def test_ecu_parameter_outside_its_range_names_file_key_value_and_range(tmp_path, key, text):
    from ecu.model import ModelError, load_model

    path = tmp_path / "model.json"
    msg = _load_error(load_model, ModelError, path, f'{{"{key}": {text}}}', key)
    assert (f"= {float(text):.10g} is outside its physical range" in msg) or "beyond any float" in msg, msg


def test_ecu_ranges_cover_the_real_drivetrains():
    import json

    from ecu.model import RANGES, DrivetrainModel, check_ranges, model_from_dict
    from tools.paper.foreign import informed_params

    assert set(RANGES) == {f for f in DrivetrainModel().as_dict() if f != "chain"}
    check_ranges(DrivetrainModel())
    truths = sorted(FOREIGN.glob("*.truth.json"))
    if not truths:
        pytest.skip(f"no foreign-sim logs at {FOREIGN}")
    for path in truths:
        truth = json.loads(path.read_text())
        for off in (0.8, 1.0, 1.2):
            model_from_dict(informed_params(truth, off), str(path))


@pytest.mark.parametrize("section,key,value", [
    ("drivetrain", "J1", HUGE_INT), ("drivetrain", "J5", "1e-9"), ("drivetrain", "K12", "1e12"),
    ("drivetrain", "gear_ratio", "0"), ("drivetrain", "backlash_angle", "0.5"),
    ("scenario", "settle_time_s", "1e308"), ("scenario", "rest_time_s", "1e6"),
    ("scenario", "idle_speed_rpm", "1e5"), ("scenario", "initial_crank_angle_rad", "-100"),
])
def test_plant_parameter_outside_its_range_is_one_error_line(tmp_path, section, key, value):
    from plant.params import ParamsError, load_params

    path = tmp_path / "plant.json"
    msg = _load_error(load_params, ParamsError, path, f'{{"{section}": {{"{key}": {value}}}}}', f"{section}.{key}")
    assert "physical range" in msg or "beyond any float" in msg, msg
    proc = subprocess.run([sys.executable, "-m", "plant", "--params", str(path), "--log", str(tmp_path / "x.log")],
                          cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and one_error_line(proc.stderr, path) == f"error: {msg}"


def test_plant_ranges_cover_the_real_drivetrains():
    import dataclasses
    import json

    from plant.params import RANGES, Drivetrain, PlantParams, Scenario, params_from_dict

    for section, cls in (("drivetrain", Drivetrain), ("scenario", Scenario)):
        assert set(RANGES[section]) == {f.name for f in dataclasses.fields(cls)}
    assert params_from_dict(PlantParams().to_dict(), require_all=True) == PlantParams()
    names = {"K23_1": "K23_stage1", "K23_2": "K23_stage2", "theta_d": "damper_limit_angle",
             "theta_g": "backlash_angle"}
    truths = sorted(FOREIGN.glob("*.truth.json"))
    if not truths:
        pytest.skip(f"no foreign-sim logs at {FOREIGN}")
    fields = {f.name for f in dataclasses.fields(Drivetrain)}
    for path in truths:
        p6 = json.loads(path.read_text())["params_6dof"]
        drivetrain = {names.get(k, k): v for k, v in p6.items() if names.get(k, k) in fields}
        assert len(drivetrain) >= 20
        params_from_dict({"drivetrain": drivetrain}, str(path))


@pytest.mark.parametrize("flag", ["--idle", "--initial-rest"])
def test_plant_pause_of_1e308_s_is_refused(tmp_path, flag):
    proc = subprocess.run([sys.executable, "-m", "plant", flag, "1e308", "--log", str(tmp_path / "x.log")],
                          cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and "must be 0" in proc.stderr and "Traceback" not in proc.stderr


def test_analyze_params_error_is_one_line_naming_the_file(tmp_path):
    path = tmp_path / "model.json"
    path.write_text(f'{{"inertia_ice": {HUGE_INT}}}')
    log = tmp_path / "empty.log"
    log.write_text("(1.0) can0 123#01\n")
    rc, err, _ = run_cli("tools.analyze", str(log), "--params", str(path), "-q")
    assert rc == 2 and "inertia_ice" in one_error_line(err, path)


# ---- DBC cycle times ---------------------------------------------------------------------

def dbc_with_isg_cycle(tmp_path: Path, ms: int) -> Path:
    text = dbc.DBC_PATH.read_text(encoding="utf-8")
    assert 'BA_ "GenMsgCycleTime" BO_ 257 10;' in text
    path = tmp_path / f"cycle{ms}.dbc"
    path.write_text(text.replace('BA_ "GenMsgCycleTime" BO_ 257 10;', f'BA_ "GenMsgCycleTime" BO_ 257 {ms};'),
                    encoding="utf-8")
    return path


@pytest.mark.parametrize("ms", [-10, 100_000_000])
def test_negative_or_absurd_cycle_time_is_a_dbc_error(tmp_path, ms):
    from ecu.frames import InputDecoder

    db = dbc.load(dbc_with_isg_cycle(tmp_path, ms))
    with pytest.raises(dbc.DbcError, match=f"IsgData: GenMsgCycleTime {ms} ms"):
        dbc.cycle_time_s(db, dbc.ISG_DATA)
    with pytest.raises(dbc.DbcError, match="IsgData: GenMsgCycleTime"):     # was: "negative dimensions"
        InputDecoder(db)


@pytest.mark.parametrize("ms", [-10, 0, 100, 100_000_000])
def test_analyze_with_a_bad_input_cycle_is_one_error_line(tmp_path, ms):
    path = dbc_with_isg_cycle(tmp_path, ms)
    log = tmp_path / "one.log"
    log.write_text("(1.0) can0 123#01\n")
    rc, err, _ = run_cli("tools.analyze", str(log), "--dbc", str(path), "-q")
    assert rc == 2 and "IsgData: GenMsgCycleTime" in one_error_line(err, path), err


def test_input_cycles_of_the_contract_are_valid():
    dbc.check_input_cycles(dbc.load())
    assert dbc.cycle_time_s(dbc.load(), dbc.ECU_RESONANCE) is None      # an event message


def test_ecu_refuses_a_bad_input_cycle_before_opening_the_bus(tmp_path):
    path = dbc_with_isg_cycle(tmp_path, 0)      # -i virtual: in-process, had it started at all
    proc = subprocess.run([sys.executable, "-m", "ecu", "--dbc", str(path), "-i", "virtual", "-c", "x"],
                          cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and "IsgData: GenMsgCycleTime none" in one_error_line(proc.stderr, path)


# ---- the ECU's retained reports ----------------------------------------------------------

def test_live_pipeline_keeps_a_ring_of_reports():
    from ecu.pipeline import EcuPipeline
    from tools.bench.memory import run_starts

    assert EcuPipeline().keep_reports == 16
    res = run_starts(20)
    assert res["reports"] == 20 and res["retained_reports"] == 16
    with pytest.raises(ValueError):
        EcuPipeline(keep_reports=0)


def test_peak_rss_stays_flat_over_many_starts():
    """The ring against every report kept (what the ECU did: +11.8 KB per start, for ever)."""
    from tools.bench.memory import rss_over_starts

    ring, every = rss_over_starts(200), rss_over_starts(200, None)
    print(f"\nring: {ring}\nevery report: {every}")
    # the current RSS: the peak can sit on a transient of the set-up for the first few MB
    assert every["retained_reports"] == 200 and every["rss_growth_mb"] > 1.5      # the measurement sees it
    assert ring["retained_reports"] == 16 and ring["rss_growth_mb"] < 1.0 and ring["growth_mb"] < 1.0


def test_offline_analysis_still_returns_every_start(tmp_path):
    from tools.analyze import analyze_logs

    log = tmp_path / "many.log"
    write_plant_log(log, "--starts", "20", "--idle", "0.3")
    result = analyze_logs(log)
    assert [s.start_id for s in result.starts] == list(range(1, 21))
