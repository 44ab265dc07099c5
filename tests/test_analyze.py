"""tools.analyze: equal to the live ECU, every log format, a foreign DBC, the corpus, errors, plots."""
import contextlib
import io
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import can
import cantools
import numpy as np
import pytest

import dbc
from ecu.model import DrivetrainModel
from ecu.frames import InputDecoder
from ecu.pipeline import EcuPipeline
from ecu.service import EcuService
from tools.analyze import main
from tools.logio.readers import iter_can_messages
from tools.logio.units import RPM, factor
from tools.rig.replay_bus import ReplayBus
from oem_support import OEM_DBC

ROOT = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "PYTHONPATH": str(ROOT)}
SHORT = ["--idle", "0.3", "--initial-rest", "0.2"]
RESULTS = ("resonance_frequency_hz", "resonance_amplitude_nm", "natural_frequency_hz", "damping_ratio",
           "keq", "gear_ratio", "inertia_isg", "inertia_ice")


def plant_log(path, starts=2):
    subprocess.run([sys.executable, "-m", "plant", "--log", str(path), "--starts", str(starts), *SHORT],
                   cwd=ROOT, env=ENV, check=True, capture_output=True, timeout=60)
    return path


@pytest.fixture(scope="module")
def log2(tmp_path_factory):
    return plant_log(tmp_path_factory.mktemp("plant") / "two.log")


def analyze(tmp_path, *args):
    """(exit code, stdout, stderr, JSON result or None) of an in-process run."""
    out = tmp_path / f"result{len(list(tmp_path.glob('result*.json')))}.json"
    o, e = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(o), contextlib.redirect_stderr(e):
        rc = main([str(a) for a in args] + ["--json", str(out), "-q"])
    assert "Traceback" not in e.getvalue()
    return rc, o.getvalue(), e.getvalue(), json.loads(out.read_text()) if out.exists() else None


@pytest.fixture(scope="module")
def ref2(log2):
    """tools.analyze's result for the plant log."""
    return analyze(log2.parent, log2)[3]


def comparable(start):
    """A start's numbers, without the run time and the keys tools.analyze adds."""
    return {k: v for k, v in start.items() if k not in ("analysis_ms", "source", "truth")}


def write_log(path, messages):
    with can.Logger(str(path)) as logger:
        for m in messages:
            logger.on_message_received(m)
    return path


# ---- results equal the live ECU's --------------------------------------------------------
def live_per_frame(path):
    """The ECU's input path frame by frame: InputDecoder in log order, then EcuPipeline."""
    decoder, pipeline = InputDecoder(), EcuPipeline()
    pipeline.set_input_cycle(decoder.cycle_s)
    for msg in iter_can_messages([path]):
        decoder.accept(msg, msg.timestamp)
        for sample in decoder.pop_samples():
            pipeline.feed(sample)
    return [r.to_dict() for r in pipeline.reports]


def live_service(path, tick_s=0.02):
    """ecu.service.EcuService itself, ticking every 20 ms of log time from the first frame."""
    bus, events = ReplayBus(), []
    service = EcuService(bus, EcuPipeline(), emit=events.append)
    msgs = list(iter_can_messages([path]))
    k, now = 0, msgs[0].timestamp
    while k < len(msgs):
        while k < len(msgs) and msgs[k].timestamp <= now + 1e-9:
            bus.append(msgs[k])
            k += 1
        service.tick(now)
        now += tick_s
    return [{k: v for k, v in e.items() if k != "event"} for e in events if e["event"] == "report"]


def test_results_equal_the_live_ecu(log2, tmp_path):
    rc, out, err, res = analyze(tmp_path, log2)
    assert rc == 0, err
    starts = [comparable(s) for s in res["starts"]]
    assert [s["start_id"] for s in starts] == [1, 2] and res["aborted"] == []
    assert starts == [comparable(s) for s in live_per_frame(log2)]      # identical numbers
    assert starts == [comparable(s) for s in live_service(log2)]
    for s in res["starts"]:
        assert s["params_accepted"] and 10 < s["resonance_frequency_hz"] < 20
        truth = s["truth"]                                               # PlantTruth by default
        assert truth["damper_torque_rmse_nm"] < 0.05 * truth["peak_damper_torque_nm"]
        assert truth["resonance_frequency_hz"] == pytest.approx(s["resonance_frequency_hz"], rel=0.15)
    f = res["frames"]
    assert f["read"] == 1536 and f["decoded"] == 1024 and f["ignored"] == 512 and f["samples"] == 512
    assert f["rejected"] == f["unknown_id"] == f["error_frames"] == f["remote_frames"] == 0
    lines = out.splitlines()
    assert lines[0].split()[:4] == ["start", "t_start", "t_end", "res"]
    assert [ln.split()[0] for ln in lines[1:]] == ["1", "2"] and "accepted" in lines[1]


@pytest.fixture(scope="module")
def log0(log2):
    """The plant log from t = 0 (formats such as ASC store times relative to the first frame),
    and tools.analyze's result for it."""
    msgs = list(iter_can_messages([log2]))
    for m in msgs:
        m.timestamp = round(m.timestamp - 0.01, 6)
    path = write_log(log2.with_name("zero.log"), msgs)
    return path, analyze(log2.parent, path)[3]


@pytest.mark.parametrize("suffix", [".asc", ".blf", ".csv", ".trc", ".log.gz", ".asc.gz", "-"])
def test_every_log_format_gives_the_same_results(log0, suffix, tmp_path):
    log0, ref = log0
    if suffix == "-":                                                   # candump text on stdin
        out = tmp_path / "stdin.json"
        r = subprocess.run([sys.executable, "-m", "tools.analyze", "-", "--json", str(out)], cwd=ROOT,
                           env=ENV, input=log0.read_bytes(), capture_output=True, timeout=60)
        assert r.returncode == 0 and b"Traceback" not in r.stderr and r.stdout.count(b"accepted") == 2
        res = json.loads(out.read_text())
    else:
        path = write_log(tmp_path / f"zero{suffix}", iter_can_messages([log0]))
        rc, _, err, res = analyze(tmp_path, path)
        assert rc == 0, err
    assert len(res["starts"]) == 2
    assert [comparable(s) for s in res["starts"]] == [comparable(s) for s in ref["starts"]]


def test_a_directory_is_one_recording_per_file(log2, tmp_path):
    logs = tmp_path / "logs"
    logs.mkdir()
    for name in ("a.log", "b.log"):
        (logs / name).write_bytes(log2.read_bytes())
    (logs / "notes.txt").write_text("not a log")
    rc, out, _, res = analyze(tmp_path, logs)
    assert rc == 0
    assert [s["start_id"] for s in res["starts"]] == [1, 2, 3, 4]
    assert [Path(s["source"]).name for s in res["starts"]] == ["a.log"] * 2 + ["b.log"] * 2
    assert res["frames"]["read"] == 2 * 1536


def test_the_same_frames_recorded_on_another_date_give_the_same_results(log2, ref2, tmp_path):
    """A log's clock is an epoch (a candump of today reads 1.77e9 s): the frames of log2 stamped a
    year and 41 years later give the same windows and numbers; only the times move."""
    import re
    stamp = re.compile(rb"^\((\d+)\.(\d+)\)", re.M)
    for days in (400, 15000):
        moved = tmp_path / f"moved{days}.log"
        moved.write_bytes(stamp.sub(lambda m: b"(%d.%s)" % (int(m.group(1)) + days * 86400, m.group(2)),
                                    log2.read_bytes()))
        res = analyze(tmp_path, moved)[3]
        assert len(res["starts"]) == len(ref2["starts"]) == 2
        for got, ref in zip(res["starts"], ref2["starts"]):
            for key in ("t_start", "t_end"):
                assert got[key] - days * 86400 == pytest.approx(ref[key], abs=1e-5)
            same = {k: v for k, v in comparable(got).items() if k not in ("t_start", "t_end")}
            assert same == {k: v for k, v in comparable(ref).items() if k not in ("t_start", "t_end")}


def close(a, b, rel=1e-9):
    """Two start entries agree to rel in every number (the resampling's spline is exact at its
    knots up to rounding)."""
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(close(a[k], b[k], rel) for k in a)
    if isinstance(a, list):
        return len(a) == len(b) and all(close(x, y, rel) for x, y in zip(a, b))
    if isinstance(a, float) and isinstance(b, float):
        return a == pytest.approx(b, rel=rel, abs=1e-12)
    return a == b


def test_the_mapped_alignment_reproduces_the_contract_path(log2, ref2, tmp_path):
    """Same-rate messages with equal timestamps: the generic path's resampling (ecu.resample)
    gives the same samples, up to rounding; our DBC's signals are means (sampling "mean")."""
    _, _, _, ours = analyze(tmp_path, log2, "--map", "engine_speed=EngineData.EngineSpeed")
    _, _, _, mapped = analyze(tmp_path, log2, "--unit", "engine_speed=rpm")     # not ours any more
    assert (ours["inputs"]["mode"], mapped["inputs"]["mode"]) == ("contract", "mapped")
    assert [comparable(s) for s in ours["starts"]] == [comparable(s) for s in ref2["starts"]]
    assert close([comparable(s) for s in mapped["starts"]], [comparable(s) for s in ref2["starts"]])


# ---- frame hygiene, starts that do not complete -----------------------------------------
def test_bad_frames_are_counted_and_change_nothing(log2, ref2, tmp_path):
    clean = list(iter_can_messages([log2]))
    dirty = []
    for i, m in enumerate(clean):
        dirty.append(m)
        t = m.timestamp
        if m.arbitration_id == 0x101 and i % 30 == 1:
            bad = bytearray(m.data)
            bad[0] ^= 0xFF                                               # E2E CRC failure
            dirty += [can.Message(timestamp=t, arbitration_id=0x101, is_extended_id=False, data=bytes(bad)),
                      can.Message(timestamp=t, arbitration_id=0x100, is_extended_id=False, data=m.data[:6]),
                      can.Message(timestamp=t, arbitration_id=0x100, is_extended_id=False, is_remote_frame=True),
                      can.Message(timestamp=t, arbitration_id=0x101, is_extended_id=False, is_fd=True, data=m.data),
                      can.Message(timestamp=t, arbitration_id=0x100, is_extended_id=True, data=m.data),
                      can.Message(timestamp=t, arbitration_id=0x555, is_extended_id=False, data=bytes(8)),
                      can.Message(timestamp=t, arbitration_id=0x4, is_error_frame=True, is_extended_id=True)]
    n = sum(1 for i, m in enumerate(clean) if m.arbitration_id == 0x101 and i % 30 == 1)
    ref = ref2
    rc, _, err, res = analyze(tmp_path, write_log(tmp_path / "dirty.log", dirty))
    assert rc == 0, err
    assert [comparable(s) for s in res["starts"]] == [comparable(s) for s in ref["starts"]]
    f = res["frames"]
    assert (f["error_frames"], f["remote_frames"], f["fd_frames"], f["unknown_id"]) == (n, n, n, 2 * n)
    assert f["rejected_by_reason"] == {"dlc": n, "crc": n} and f["rejected"] == 2 * n


def cut(log2, tmp_path, name, keep):
    return write_log(tmp_path / name, [m for m in iter_can_messages([log2]) if keep(m)])


def test_logs_without_a_complete_start_exit_1_and_say_why(log2, tmp_path):
    cases = {"rest.log": (lambda m: m.timestamp < 0.15, "the engine never started"),
             "midway.log": (lambda m: m.timestamp < 1.0,
                            "start 1 aborted at t = 0.990 s: the log ended during the start"),
             "noisg.log": (lambda m: m.arbitration_id != 0x101, "no frame in the log for motor_speed")}
    for name, (keep, why) in cases.items():
        rc, out, err, res = analyze(tmp_path, cut(log2, tmp_path, name, keep))
        assert rc == 1 and why in err.splitlines()[-1] and err.splitlines()[-1].startswith("error: ")
        assert res["starts"] == []
    broken = []
    for m in iter_can_messages([log2]):
        if m.arbitration_id == 0x100:
            m.data = bytes([m.data[0] ^ 1]) + bytes(m.data[1:])
        broken.append(m)
    rc, _, err, res = analyze(tmp_path, write_log(tmp_path / "crc.log", broken))
    assert rc == 1 and res["frames"]["rejected_by_reason"] == {"crc": 512}
    assert err.splitlines()[-1] == ("error: no complete engine start: no usable input sample: no EngineData "
                                    "frame passed the checks (rejected frames: crc 512)")


def test_an_input_timeout_aborts_the_start_as_in_the_ecu(log2, tmp_path):
    gap = cut(log2, tmp_path, "gap.log", lambda m: not (m.arbitration_id == 0x101 and 0.5 < m.timestamp < 0.6))
    rc, _, err, res = analyze(tmp_path, gap)
    assert rc == 0
    assert [(a["start_id"], a["reason"]) for a in res["aborted"]] == [(1, "IsgData timeout")]
    assert [s["start_id"] for s in res["starts"]] == [2]
    assert [f["fault"] for f in res["faults"]] == ["IsgData timeout"]


def test_a_log_at_another_cycle_than_the_dbc_is_reported(tmp_path):
    log = tmp_path / "c20.log"
    subprocess.run([sys.executable, "-m", "plant", "--log", str(log), "--starts", "1", "--cycle-ms", "20", *SHORT],
                   cwd=ROOT, env=ENV, check=True, capture_output=True, timeout=60)
    rc, _, err, res = analyze(tmp_path, log)
    assert "the input frames come every 20 ms, the DBC's cycle time is 10 ms: the ECU measured" in err
    assert rc == 0 and res["starts"][0]["resonance_frequency_hz"] == pytest.approx(14.6, rel=0.05)
    rc, _, _, mapped = analyze(tmp_path, log, "--unit", "motor_torque=Nm")    # the generic path agrees
    assert rc == 0 and mapped["inputs"]["cycle_s"] == 0.02
    assert mapped["starts"][0]["resonance_frequency_hz"] == pytest.approx(14.6, rel=0.05)


def test_a_log_without_timestamps_is_bad_input(log2, tmp_path):
    path = tmp_path / "nots.log"
    path.write_text("".join(line.split(" ", 1)[1] for line in log2.read_text().splitlines(True)))
    rc, _, err, _ = analyze(tmp_path, path)
    assert rc == 2 and "no timestamps" in err


# ---- a foreign DBC -------------------------------------------------------------------------
OEM_MAP = ["--map", "engine_speed=EMS_Engine.EMS_EngSpd", "--map", "motor_speed=MCU_Status.MCU_Spd",
           "--map", "motor_torque=MCU_Status.MCU_TrqAct", "--map", "fuel_injection=EMS_Engine.EMS_FuelInj"]


def to_oem(log2, tmp_path, engine_every=1, motor_shift=0.0):
    """The plant log re-encoded with the OEM DBC (engine every n-th cycle, motor frames later)."""
    path = tmp_path / f"oem{engine_every}.dbc"
    path.write_text(OEM_DBC.format(engine_ms=10 * engine_every))
    ours, oem = dbc.load(), cantools.database.load_file(str(path))
    eng, mcu = oem.get_message_by_name("EMS_Engine"), oem.get_message_by_name("MCU_Status")
    out, n = [], 0
    for m in iter_can_messages([log2]):
        v = ours.decode_message(m.arbitration_id, m.data, decode_choices=False)
        if m.arbitration_id == 0x100:
            n += 1
            if (n - 1) % engine_every == 0:
                out.append(can.Message(timestamp=m.timestamp, arbitration_id=eng.frame_id, is_extended_id=False,
                                       data=eng.encode({"EMS_EngSpd": v["EngineSpeed"],
                                                        "EMS_FuelInj": v["FuelInjection"]})))
        elif m.arbitration_id == 0x101:
            out.append(can.Message(timestamp=m.timestamp + motor_shift, arbitration_id=mcu.frame_id,
                                   is_extended_id=False,
                                   data=mcu.encode({"MCU_TrqAct": v["IsgTorque"], "MCU_Spd": v["IsgSpeed"]})))
        else:
            out.append(m)                                                # PlantTruth: unknown to the OEM DBC
    out.sort(key=lambda m: m.timestamp)
    return path, write_log(tmp_path / f"oem{engine_every}.log", out)


def test_foreign_dbc_same_instants(log2, ref2, tmp_path):
    """Both messages at 10 ms, sampled at the same instants, the torque a mean over the cycle
    (--sampling): the same values as our DBC; the differences come from the OEM resolutions
    (0.25 rpm, 0.1 N·m against 0.125 rpm, 0.05 N·m).  Measured: resonance ≤ 0.03 %, f_n ≤ 0.1 %,
    Keq ≤ 0.3 %, J ≤ 0.8 %, ζ ≤ 8.4 % (the chain's damping beyond the damper's is fitted, and the
    coarser speeds move it: 2.8 % while only the damper's C was known).  (A 3 ms offset of the motor's *timestamps* alone would be
    read as a 3 ms sampling phase: timestamps cannot tell latency from phase; ecu.resample.)"""
    ref = ref2
    dbc_path, log = to_oem(log2, tmp_path)
    params = tmp_path / "nominal.json"            # the same nominal model (else: blind, --identify)
    params.write_text(json.dumps(DrivetrainModel().as_dict()))
    nominal = ["--params", str(params), "--sampling", "motor_torque=mean"]
    rc, _, err, res = analyze(tmp_path, log, "--dbc", dbc_path, *OEM_MAP, *nominal)
    assert rc == 0, err
    assert res["inputs"]["mode"] == "mapped" and res["inputs"]["cycle_s"] == 0.01
    assert res["frames"]["unknown_id"] == 512 and res["frames"]["decoded"] == 1024
    assert len(res["starts"]) == 2
    tol = {"resonance_frequency_hz": 0.005, "resonance_amplitude_nm": 0.02, "natural_frequency_hz": 0.005,
           "damping_ratio": 0.12, "keq": 0.02, "gear_ratio": 0.001, "inertia_isg": 0.02, "inertia_ice": 0.02}
    for a, b in zip(res["starts"], ref["starts"]):
        assert a["t_start"] == pytest.approx(b["t_start"], abs=1e-6)
        assert a["params_accepted"]
        for key, rel in tol.items():
            assert a[key] == pytest.approx(b[key], rel=rel), key
    db = cantools.database.load_file(str(dbc_path))
    for suffix, text in ((".kcd", db.as_kcd_string()), (".sym", db.as_sym_string())):   # other formats
        other = dbc_path.with_suffix(suffix)
        other.write_text(text)
        rc, _, err, same = analyze(tmp_path, log, "--dbc", other, *OEM_MAP, *nominal)
        assert rc == 0 and [comparable(s) for s in same["starts"]] == [comparable(s) for s in res["starts"]]


def test_foreign_dbc_slower_engine_message(log2, ref2, tmp_path):
    """Engine speed every 20 ms (every other 10 ms mean, so the frames misstate their own
    period): the sample clock becomes the engine's 20 ms, the motor averaged to it.  Measured:
    both starts found, the learning rejects both (too few loaded rows at 50 Hz); resonance
    −10.9 / −12.7 % (its true torque's 50 Hz read differs too)."""
    ref = ref2
    dbc_path, log = to_oem(log2, tmp_path, engine_every=2)
    rc, _, err, res = analyze(tmp_path, log, "--dbc", dbc_path, *OEM_MAP, "--sampling", "motor_torque=mean")
    assert rc == 0, err
    assert any("is averaged to the sample clock" in w for w in res["warnings"])
    assert len(res["starts"]) == 2
    for a, b in zip(res["starts"], ref["starts"]):
        assert a["t_start"] == pytest.approx(b["t_start"], abs=0.011)
        assert a["resonance_frequency_hz"] == pytest.approx(b["resonance_frequency_hz"], rel=0.15)
        assert not a["params_accepted"]


def test_mapping_errors_exit_2_with_near_matches(log2, tmp_path):
    dbc_path, log = to_oem(log2, tmp_path)
    bad = [a.replace("MCU_TrqAct", "MCU_TrqAkt") for a in OEM_MAP]
    rc, _, err, _ = analyze(tmp_path, log, "--dbc", dbc_path, *bad)
    assert rc == 2 and "near matches: MCU_Status.MCU_TrqAct" in err and err.count("error:") == 1
    rc, _, err, _ = analyze(tmp_path, log, "--dbc", dbc_path, *OEM_MAP[:4])
    assert rc == 2 and "required role(s) motor_torque" in err
    rc, _, err, _ = analyze(tmp_path, log, "--dbc", dbc_path, *OEM_MAP, "--map", "torque=X.Y")
    assert rc == 2 and "unknown role 'torque'" in err
    rc, _, err, _ = analyze(tmp_path, log, "--dbc", dbc_path, *OEM_MAP, "--unit", "motor_torque=%")
    assert rc == 2 and "unknown torque unit '%'" in err
    nounit = tmp_path / "nounit.dbc"
    nounit.write_text(dbc_path.read_text().replace('"rpm"', '""'))
    rc, _, err, _ = analyze(tmp_path, log, "--dbc", nounit, *OEM_MAP)
    assert rc == 2 and "MCU_Status.MCU_Spd (motor_speed): missing speed unit" in err
    rc, _, err, res = analyze(tmp_path, log, "--dbc", nounit, *OEM_MAP, "--unit", "motor_speed=U/min")
    assert rc == 0 and len(res["starts"]) == 2
    for args, why in (([tmp_path / "missing.log"], "no such file"), ([log, "--dbc", tmp_path / "x.dbc"], "x.dbc")):
        rc, _, err, _ = analyze(tmp_path, *args)
        assert rc == 2 and why in err


@pytest.mark.parametrize("unit,kind,value", [
    ("rpm", "speed", RPM), ("1/min", "speed", RPM), ("U/min", "speed", RPM), ("min-1", "speed", RPM),
    ("min⁻¹", "speed", RPM), ("rad/s", "speed", 1.0), ("Hz", "speed", 2 * np.pi), ("rev/s", "speed", 2 * np.pi),
    ("Nm", "torque", 1.0), ("N·m", "torque", 1.0), ("N.m", "torque", 1.0), ("kNm", "torque", 1e3),
    ("daNm", "torque", 10.0), ("mNm", "torque", 1e-3), ("0.5*Nm", "torque", 0.5), ("m/s", "speed", None),
    ("", "torque", None), ("rpm", "torque", None)])
def test_units(unit, kind, value):
    assert factor(kind, unit) == (None if value is None else pytest.approx(value))


# ---- the third-party corpus -----------------------------------------------------------------
def test_every_corpus_file_is_handled(corpus, tmp_path):
    logs = sorted(p for p in corpus.rglob("*") if p.is_file() and p.suffix not in (".dbc", ".md"))
    for log in logs:                                     # none holds our messages: exit 1, a reason
        rc, _, err, res = analyze(tmp_path, log)
        assert rc == 1 and err.splitlines()[-1].startswith("error: no complete engine start: "), log
    motec, motec_dbc = corpus / "motec/can_sample_first6s.log", corpus / "motec/sample_can_spec.dbc"
    rc, _, err, _ = analyze(tmp_path, motec, "--dbc", motec_dbc, "--map", "engine_speed=ID_140.RPM")
    assert rc == 2 and "required role(s) motor_speed, motor_torque" in err
    for path in sorted(corpus.rglob("*.dbc")):
        db = None if path.name == "test.dbc" else cantools.database.load_file(str(path))
        if db is None:
            rc, _, err, _ = analyze(tmp_path, motec, "--dbc", path)
            assert rc == 2 and err.startswith("error: ") and "test.dbc" in err
            continue
        sig = next(f"{m.name}.{s.name}" for m in db.messages for s in m.signals if s.length > 1)
        log = corpus / "cantools/candump-2021-01-04_180521.log" if path.name == "abs.dbc" else motec
        maps = [f"--map={r}={sig}" for r in ("engine_speed", "motor_speed", "motor_torque")]
        units = ["--unit=engine_speed=rpm", "--unit=motor_speed=rpm", "--unit=motor_torque=Nm"]
        rc, _, err, _ = analyze(tmp_path, log, "--dbc", path, *maps, *units)
        assert rc == 1 and "error: no complete engine start: " in err, (path, err)
    rc, _, err, _ = analyze(tmp_path, motec, "--dbc", motec_dbc, "--map", "engine_speed=ID_140.RPM",
                            "--map", "motor_speed=ID_D4.WS_FL", "--map", "motor_torque=ID_D1.BRAKE",
                            "--unit", "motor_speed=rad/s", "--unit", "motor_torque=Nm")
    assert rc == 1 and "the engine was never at rest" in err and "741" in err


# ---- plots -----------------------------------------------------------------------------------
def test_plot_one_figure_per_start(log2, tmp_path, monkeypatch):
    rc, _, err, _ = analyze(tmp_path, log2, "--plot", tmp_path / "fig.png")
    assert rc == 0, err
    for n in (1, 2):
        png = (tmp_path / f"fig-start{n}.png").read_bytes()
        assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 20000
    monkeypatch.setitem(sys.modules, "matplotlib", None)
    rc, _, err, _ = analyze(tmp_path, log2, "--plot", tmp_path / "no.png")
    assert rc == 2 and err.strip() == "error: matplotlib is not installed: pip install matplotlib"


# ---- optional: the live ECU on a bus (private network namespace only) ----------------------
def test_live_ecu_on_a_bus_agrees_with_the_recorded_frames(live, tmp_path):
    """The frames a listener recorded on the bus carry its receive times, not the ECU's, so the
    start window may end one sample apart: compare within a tolerance."""
    ecu = live.ecu("--max-starts", "1")
    live.plant("--starts", "1", "--idle", "0.3")
    report = ecu.wait_for("report", 60)
    time.sleep(0.3)
    path = write_log(tmp_path / "bus.log", list(live.collector.raw))
    rc, _, err, res = analyze(tmp_path, path)
    assert rc == 0, err
    (start,) = res["starts"]
    assert start["samples"] == pytest.approx(report["samples"], abs=2)
    assert start["t_end"] - start["t_start"] == pytest.approx(report["t_end"] - report["t_start"], abs=0.025)
    for key in RESULTS:
        assert start[key] == pytest.approx(report[key], rel=0.02), key
