"""Logs of a drivetrain simulator this project did not write (../shared/foreign-sim: its own
integrator, engine, ISG speed loop, sensors and bus; a foreign DBC; truth files).  In-process
tools.analyze, informed mode as the folder's README defines it (the design data exact, Keq, J_ISG
and J_ICE 20 % low) and blind (no --params: ecu.identify).  The bounds are ~1.5 x the errors measured (the commit that last set them says where).
Skipped where ../shared/foreign-sim is absent."""
import contextlib
import io
import json
from pathlib import Path

import pytest

from tools import analyze
from tools.paper.foreign import informed_params

FOREIGN = Path(__file__).resolve().parents[1].parent / "shared" / "foreign-sim"
pytestmark = pytest.mark.skipif(not FOREIGN.is_dir(), reason=f"{FOREIGN} absent (the foreign-vehicle logs)")


def run(name: str, tmp_path, *extra: str, blind: bool = False) -> tuple[dict, dict]:
    truth = json.loads((FOREIGN / f"{name}.truth.json").read_text())
    params, out = tmp_path / "params.json", tmp_path / "out.json"
    params.write_text(json.dumps(informed_params(truth)))
    args = [str(FOREIGN / truth["log_file"]), "--dbc", str(FOREIGN / Path(truth["dbc"]).name),
            *([] if blind else ["--params", str(params)]), "--json", str(out), "-q", *extra]
    for role, sig in truth["mapping"].items():
        args += ["--map", f"{role}={sig}"]
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
        assert analyze.main(args) == 0
    return truth, json.loads(out.read_text())


# name: measured |error| % (resonance, natural frequency, Keq, i, J_ISG, J_ICE), by default: two
# senders, so the engine speed's timing is fitted (the simulator's EMS frames leave 0.2 ms later
# after their sample than the MCU's) and i comes from the speeds' ratio (tools.replay).  J_ISG is
# the inertia the ISG's speed sees, which leaves out the part of J3 that moves with the engine (J3
# sits between the damper and a soft shaft; the eq.-6 reduction lumps it on the ISG side): the
# simulator's own 1 kHz torques give −4.6 / −6.6 % for these two.
MEASURED = {
    "simA05_case05_f16p80_1start_clean": (0.20, 0.27, 1.50, 0.00, 3.93, 3.51),   # engine 10 ms, motor 5 ms
    "simB05_case05_f18p90_1start_clean": (0.16, 0.28, 0.53, 0.01, 4.82, 1.57),   # both 10 ms
    # no gear lash in the design data: every unfired row in the ISG fit (ecu.analysis.learn; with
    # the loaded rows alone this start's natural frequency was 4.82 % off, Keq 5.72, J_ICE 16.5)
    "simA07_case07_f20p00_1start_noisy": (0.00, 0.03, 0.78, 0.04, 3.73, 0.26),
}


# --no-estimate-timing: the timestamps taken as the sample instants
MEASURED_NO_TIMING = {
    "simA05_case05_f16p80_1start_clean": (0.20, 0.04, 2.92, 0.10, 8.62, 1.85),
    "simB05_case05_f18p90_1start_clean": (0.16, 0.09, 8.74, 0.01, 2.11, 9.88),
}


# blind: the log, the DBC and the mapping only (ecu.identify, then the learning), measured
MEASURED_BLIND = {
    "simA05_case05_f16p80_1start_clean": (0.19, 0.26, 1.66, 0.00, 3.76, 3.60),
    "simB05_case05_f18p90_1start_clean": (0.16, 0.27, 0.66, 0.01, 4.67, 1.64),
}
CASES = ([(n, "informed") for n in sorted(MEASURED)] + [(n, "no-timing") for n in sorted(MEASURED_NO_TIMING)]
         + [(n, "blind") for n in sorted(MEASURED_BLIND)])


@pytest.mark.parametrize("name,mode", CASES)
def test_learning_on_a_foreign_drivetrain(name, mode, tmp_path):
    truth, res = run(name, tmp_path, *(["--no-estimate-timing"] if mode == "no-timing" else []), blind=mode == "blind")
    (start,), (true,) = res["starts"], truth["starts"]
    assert start["params_accepted"], start["reasons"]
    got = {"resonance": start["resonance_frequency_hz"] / true["f_res_true_torque_cwt"],
           "natural": start["natural_frequency_hz"] / true["f2_eigen_stage2"],
           "keq": start["keq"] / true["keq"], "i": start["gear_ratio"] / true["gear_ratio"],
           "inertia_isg": start["inertia_isg"] / true["inertia_isg"],
           "inertia_ice": start["inertia_ice"] / true["inertia_ice"]}
    assert start["model_source"] == ("identified" if mode == "blind" else "nominal")
    table = {"informed": MEASURED, "no-timing": MEASURED_NO_TIMING, "blind": MEASURED_BLIND}[mode]
    for (key, ratio), measured in zip(got.items(), table[name]):
        assert abs(ratio - 1) * 100 <= max(1.5 * measured, 0.1), (key, 100 * (ratio - 1), measured)


def test_blind_starts_seed_each_other(tmp_path):
    """A two-start log, blind: the first start runs on the model identified from its own samples,
    the second on the first's learned set, both saying what they assumed."""
    _, res = run("simA06_case06_f18p40_2starts_clean", tmp_path, blind=True)
    assert [s["model_source"] for s in res["starts"]] == ["identified", "learned"]
    assert all(s["params_accepted"] and any("linear" in a for a in s["assumptions"]) for s in res["starts"])


def test_bad_mappings_give_reasons_not_numbers(tmp_path):
    """A torque in the wrong unit scales every learned value alike (f_n stays): the observer on
    that model leaves the physical range, so nothing is accepted, and the reason says why."""
    truth, res = run("simA03_case03_f14p00_1start_clean", tmp_path, "--unit", "motor_torque=10*Nm", blind=True)
    (start,) = res["starts"]
    assert not start["params_accepted"]
    assert any("contradicts the sensors" in r for r in start["reasons"])


def test_a_wheel_speed_as_engine_speed_is_no_start_with_its_reason(tmp_path):
    truth = json.loads((FOREIGN / "simA03_case03_f14p00_1start_clean.truth.json").read_text())
    args = [str(FOREIGN / truth["log_file"]), "--dbc", str(FOREIGN / "simA_vehicle.dbc"), "-q",
            "--map", "engine_speed=ESC_WhlSpd.WhlSpdFL", "--unit", "engine_speed=rpm",
            *(f"--map={r}={s}" for r, s in truth["mapping"].items() if r != "engine_speed")]
    err = io.StringIO()
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(err):
        assert analyze.main(args) == 1
    assert "the engine never started" in err.getvalue()


# ---- the live ECU's code path on a foreign vehicle ------------------------------------------
def contract_frames(name: str):
    """A foreign log moved to our contract (EngineData / IsgData with E2E, 10 ms): every role on
    the engine's sample clock (ecu.resample, as tools.analyze's mapped path does), encoded by the
    plant's FrameEncoder: what a gateway in front of the ECU would send."""
    import numpy as np

    import dbc
    from ecu.resample import fit_grid, hold_to_clock, to_clock
    from plant.can_front import FrameEncoder
    from plant.simulate import Sample
    from tools.decode import decode_arrays

    truth = json.loads((FOREIGN / f"{name}.truth.json").read_text())
    arrays = decode_arrays(str(FOREIGN / truth["log_file"]), str(FOREIGN / Path(truth["dbc"]).name))
    ems, mcu = arrays["EMS_1"], arrays["MCU_2"]
    g_e, g_m = fit_grid(ems["timestamp"]), fit_grid(mcu["timestamp"])
    t = g_e.instants[1:]
    engine = to_clock(g_e, ems["EngSpd"], "mean", t, g_e.period)          # rpm stays rpm
    motor = to_clock(g_m, mcu["MotSpd"], "mean", t, g_e.period)
    torque = to_clock(g_m, mcu["MotTrq"], "point", t, g_e.period)
    fuel = hold_to_clock(g_e, ems["FuelInj"], t, 0.03)
    enc = FrameEncoder(dbc.load())
    frames = []
    for k in np.flatnonzero(np.isfinite(engine) & np.isfinite(motor) & np.isfinite(torque)):
        s = Sample(float(t[k]), float(engine[k]), float(motor[k]), float(torque[k]), bool(fuel[k] > 0.5),
                   0.0, 0.0, 0.0, 0, "idle")
        frames += enc.encode(s)[:2]                                       # no PlantTruth
    return truth, frames


@pytest.mark.parametrize("blind", [False, True])
def test_the_live_ecu_learns_a_foreign_vehicle(blind, tmp_path):
    """ecu.service.EcuService (the live ECU's tick loop, on the frames' own clock) with the
    vehicle's design data (python -m ecu --params) or blind (--identify) learns the foreign
    drivetrain, and tools.analyze on the same frames gives the same numbers."""
    import can

    from ecu.model import model_from_dict
    from ecu.pipeline import EcuPipeline
    from ecu.service import EcuService
    from tools.rig.replay_bus import ReplayBus

    name = "simB05_case05_f18p90_1start_clean"
    truth, frames = contract_frames(name)
    model = None if blind else model_from_dict(informed_params(truth))
    pipe = EcuPipeline(identify=True) if blind else EcuPipeline(model=model)
    bus, events = ReplayBus(), []
    svc = EcuService(bus, pipe, emit=events.append)
    now = frames[0].timestamp
    for msg in frames:
        while msg.timestamp > now:
            svc.tick(now)
            now += 0.02
        bus.append(msg)
    for _ in range(20):
        svc.tick(now)
        now += 0.02
    (report,) = [e for e in events if e["event"] == "report"]
    true = truth["starts"][0]
    assert report["params_accepted"], report["reasons"]
    assert report["model_source"] == ("identified" if blind else "nominal")
    assert abs(report["natural_frequency_hz"] / true["f2_eigen_stage2"] - 1) < 0.02
    assert abs(report["keq"] / true["keq"] - 1) < 0.06
    log = tmp_path / "contract.log"
    with can.Logger(str(log)) as logger:
        for m in frames:
            logger.on_message_received(m)
    params = tmp_path / "params.json"
    params.write_text(json.dumps(informed_params(truth)))
    out = tmp_path / "out.json"
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
        assert analyze.main([str(log), "--json", str(out), "-q",
                             *(["--identify"] if blind else ["--params", str(params)])]) == 0
    (start,) = json.loads(out.read_text())["starts"]
    for key in ("resonance_frequency_hz", "natural_frequency_hz", "keq", "gear_ratio", "inertia_isg",
                "inertia_ice", "model_source", "params_accepted"):
        assert start[key] == pytest.approx(report[key], rel=1e-9) if isinstance(start[key], float) \
            else start[key] == report[key], key


def test_the_foreign_report(tmp_path):
    """tools.paper.foreign on a folder of one log: both modes, a summary against the targets,
    one row per start with its reasons, the known causes."""
    from tools.paper import foreign
    name = "simB03_case03_f15p80_1start_clean"
    folder = tmp_path / "logs"
    folder.mkdir()
    for f in (f"{name}.log", f"{name}.truth.json", "simB_vehicle.dbc"):
        (folder / f).symlink_to(FOREIGN / f)
    out = tmp_path / "foreign.md"
    with contextlib.redirect_stdout(io.StringIO()):
        assert foreign.main([str(folder), "--out", str(out), "--json", str(tmp_path / "f.json")]) == 0
    text = out.read_text()
    assert "## informed" in text and "## blind" in text and "| starts learned | 1/1 |" in text
    assert text.count(f"| {name} | 1 |") == 2 and "Where the misses come from" in text
    rows = json.loads((tmp_path / "f.json").read_text())
    assert rows["blind"]["rows"][0]["model_source"] == "identified"
    assert rows["informed"]["summary"]["natural"][0] < 1.0
    with contextlib.redirect_stderr(io.StringIO()):
        assert foreign.main([str(tmp_path), "--out", str(out)]) == 2        # no truth files
