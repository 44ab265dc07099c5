"""Real SocketCAN: the ECU (and the plant) on vcan0, captured with candump, replayed with canplayer.

The path of the users' Linux rig, for real: kernel SocketCAN (``-i socketcan -c vcan0``), the
can-utils ``candump -L`` / ``canplayer`` and the ``cantools decode`` CLI.  One run (module
fixture ``vcan``) is done by ``python -m tools.rig.vcan_check``; the tests check its results here:

* native (this kernel has SocketCAN; vcan0 is used or brought up with tools/rig/vcan_setup.sh):
  phase ``live`` = candump + ECU + plant as processes, one start; phase ``replay`` =
  candump + ECU + ``canplayer -I plant.log vcan0=<iface in the log>`` of a log that the plant
  recorded here (``python -m plant --log``, simulated timestamps).
* vm (no SocketCAN here, ``../shared/tools/run-in-vcan-vm`` set up): the plant log is recorded
  on this host, then ONE VM run (QEMU/TCG, ~16x slower user space) does phase ``replay``
  inside; the capture and the ECU's JSON lines come back through VCANVM_RWDIR.  A live Python
  plant in the VM does not keep its 10 ms cycle (measured: 137-192 late cycles of 266, gaps up
  to 65 ms, so the ECU's input timeout aborted the start in 2 of 5 runs), so there the replay
  is the only phase.
  The VM is then a test of the ECU on slow hardware: its ticks overrun, but because the
  estimator works on frame timestamps and alive counters, its result must equal the offline
  analysis of the same frames.

Checks per phase: every plant frame is in the capture and keeps its cycle; the real
``cantools decode`` CLI and ``tools.decode`` decode the capture alike; the ECU's result frames
are there and carry its JSON report; the offline analysis of the capture (ecu.frames.InputDecoder
+ ecu.pipeline.EcuPipeline, and ``python -m tools.analyze`` when it exists) reproduces the live
result; for the replay, the result also matches the offline analysis of the recorded log itself
(within 1e-4: the replay's timestamps jitter, see the last test).

Selection: marker ``vcan``; the module runs only when selected with ``-m vcan`` (or
VCAN_TESTS=1), so ``make test`` never boots the VM — ``.ci/run`` runs it as a second pytest.
No SocketCAN and no usable VM: skip with the reason, or fail when VCAN_REQUIRED=1 (CI).
Knobs: VCAN_MODE=native|vm (force), VCAN_CHANNEL (vcan0), VCANVM_TOOL (path of
run-in-vcan-vm), VCANVM_TIMEOUT (default here 400 s), VCANVM_* of run-in-vcan-vm.
"""
from __future__ import annotations

import csv
import json
import os
import re
import shlex
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from vcan_support import (CHANNEL, CYCLE_BOUNDS, PLANT_ARGS, PLANT_IDS, REL_TOL, REPLAY_MAX_SAMPLES,
                          REPLAY_REL_TOL, REQUIRED, RESULT_MESSAGES, ROOT, TS_TOL, VM_TOOL, Capture, Phase,
                          Run, _selected, _stall_hint, analyze_cli_reports, choose_mode, compare_reports,
                          offline_reports)

import dbc

pytestmark = pytest.mark.vcan

def _record_plant_log(path: Path) -> None:
    r = subprocess.run([sys.executable, "-m", "plant", "--log", str(path), *PLANT_ARGS],
                       cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, f"plant --log failed: {r.stderr}"


@pytest.fixture(scope="module")
def vcan(request, tmp_path_factory):
    if not _selected(request.config):
        pytest.skip(NOT_SELECTED)
    mode, why = choose_mode()
    if mode is None:
        (pytest.fail if REQUIRED else pytest.skip)(why)
    base = tmp_path_factory.mktemp("vcan")
    out = base / "out"
    out.mkdir()
    plant_log = base / "plant.log"
    _record_plant_log(plant_log)
    phases = "live,replay" if mode == "native" else "replay"
    cmd = [sys.executable, "-m", "tools.rig.vcan_check", "--setup", "--out", str(out), "--channel", CHANNEL,
           "--phases", phases, "--replay", str(plant_log), "--plant-args", " ".join(PLANT_ARGS)]
    t0 = time.monotonic()
    if mode == "vm":
        vm_timeout = int(os.environ.get("VCANVM_TIMEOUT", "400"))
        env = {**os.environ, "VCANVM_RWDIR": str(out), "VCANVM_TIMEOUT": str(vm_timeout)}
        proc = subprocess.run([str(VM_TOOL), shlex.join(cmd)], cwd=ROOT, env=env,
                              capture_output=True, text=True, timeout=vm_timeout + 60)
    else:
        proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=600)
    wall = time.monotonic() - t0
    report_file = out / "vcan_check.json"
    assert report_file.is_file(), (f"{mode} run gave no results (rc {proc.returncode}):\n"
                                   f"{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}")
    summary = json.loads(report_file.read_text())
    # a phase that could not run is fatal here; an ECU that ran but gave no (or a wrong)
    # result is what the tests below report, each with its own message
    broken = [p for p in summary["phases"] if "error" in p or p.get("canplayer_rc", p.get("plant_rc")) != 0]
    assert not broken, (f"{mode} run failed (rc {proc.returncode}): {broken}\n"
                        f"{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}")
    run = Run(mode, out, plant_log, summary, wall, {})
    for p in summary["phases"]:
        events = [json.loads(line) for line in (out / f"{p['phase']}.ecu.jsonl").read_text().splitlines()]
        run.phases[p["phase"]] = Phase(p["phase"], p, Capture.read(out / f"{p['phase']}.capture.log"), events)
    run.figures.update(mode=mode, run_wall_s=round(wall, 1), inner_wall_s=summary["wall_s"],
                       uname=summary["uname"]["release"])
    if mode == "vm":
        run.figures["vm_overhead_s"] = round(wall - summary["wall_s"], 1)   # boot, python start, shutdown
    yield run
    _print_figures(request.config, run)


def _print_figures(config, run: Run) -> None:
    """The measured figures: on the terminal (past pytest's capture) and in $VCAN_FIGURES."""
    text = json.dumps(run.figures, indent=1, default=float)
    if os.environ.get("VCAN_FIGURES"):
        Path(os.environ["VCAN_FIGURES"]).write_text(text + "\n")
    tr = config.pluginmanager.get_plugin("terminalreporter")
    capture = config.pluginmanager.get_plugin("capturemanager")
    if tr is None or capture is None:
        return
    with capture.global_and_fixture_disabled():
        tr.write_line("")
        tr.write_sep("-", f"vcan figures ({run.mode})")
        tr.write_line(text)


def _phase_names() -> list[str]:
    """Phases a run here will have (decided without side effects, at collection)."""
    if os.environ.get("VCAN_MODE") == "vm":
        return ["replay"]
    try:
        socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW).close()
    except (AttributeError, OSError):
        return ["replay"]           # the VM: a live plant there misses its cycle (see above)
    return ["live", "replay"]


NOT_SELECTED = ("real SocketCAN / vcan VM test: runs only when selected with -m vcan "
                "(.ci/run does) or VCAN_TESTS=1")


def pytest_generate_tests(metafunc):
    if not _selected(metafunc.config):     # one skip line for the module, not one per test
        pytest.skip(NOT_SELECTED, allow_module_level=True)
    if "phase" in metafunc.fixturenames:
        metafunc.parametrize("phase", _phase_names(), indirect=True)


@pytest.fixture
def phase(request, vcan) -> Phase:
    if request.param not in vcan.phases:     # SocketCAN here, but vcan0 could not be set up
        pytest.skip(f"phase {request.param!r} not run in mode {vcan.mode}: a live Python plant "
                    "under TCG misses its 10 ms cycle (gaps up to 65 ms measured, the ECU's input "
                    "timeout aborted the start in 2 of 5 runs), so the VM replays the plant's log")
    return vcan.phases[request.param]


# --------------------------------------------------------------------------- tests
def test_capture_holds_every_plant_frame(phase, vcan):
    t, ids, data = phase.capture.plant()
    if phase.name == "replay":
        rec = Capture.read(vcan.plant_log)
        assert len(ids) == len(rec.ids), f"capture has {len(ids)} plant frames, the log {len(rec.ids)}"
        assert (ids == rec.ids).all() and (data == rec.data).all(), "replayed frames differ from the log"
    else:
        done = [e for e in phase.info["plant_events"] if e.get("event") == "done"]
        assert done and done[0]["frames"] == len(ids), (done, len(ids))
    for name in ("EngineData", "IsgData"):       # E2E alive counters: none lost, none repeated
        counters = data[ids == PLANT_IDS[name], 1] & 0x0F
        steps = np.diff(counters.astype(int)) % 15
        assert (steps == 1).all(), f"{name}: alive counter steps {sorted(set(steps.tolist()))}"


def _cycle_stats(t: np.ndarray, cycle: float) -> dict:
    d = np.diff(t)
    ms = lambda x: round(1e3 * float(x), 3)
    return {"n": int(t.size), "mean_ms": round(1e3 * float(d.mean()), 4), "median_ms": ms(np.median(d)),
            "std_ms": ms(d.std()), "p1_ms": ms(np.percentile(d, 1)), "p99_ms": ms(np.percentile(d, 99)),
            "min_ms": ms(d.min()), "max_ms": ms(d.max()),
            "within_2ms": round(float(np.mean(np.abs(d - cycle) <= 2e-3)), 3),
            "within_5ms": round(float(np.mean(np.abs(d - cycle) <= 5e-3)), 3)}


def test_plant_frames_keep_their_cycle(phase, vcan):
    db = dbc.load()
    bounds = CYCLE_BOUNDS[vcan.mode]
    figures = vcan.figures.setdefault("cycle_" + phase.name, {})
    problems = []
    for name, frame_id in PLANT_IDS.items():
        cycle = dbc.cycle_time_s(db, name)
        t, _ = phase.capture.of(frame_id)
        s = figures[name] = _cycle_stats(t, cycle)
        if abs(s["median_ms"] - 1e3 * cycle) > bounds["median_ms"]:
            problems.append(f"{name}: median interval {s['median_ms']:.3f} ms")
        if abs(s["mean_ms"] / (1e3 * cycle) - 1) > bounds["mean_rel"]:
            problems.append(f"{name}: mean interval {s['mean_ms']:.4f} ms")
        d = np.diff(t)
        bulk = float(np.mean(np.abs(d - cycle) <= 1e-3 * bounds["bulk_ms"]))
        if bulk < bounds["bulk"]:
            problems.append(f"{name}: only {100 * bulk:.1f} % of the intervals within "
                            f"±{bounds['bulk_ms']:g} ms of {1e3 * cycle:g} ms")
        if bounds["max_cycles"] and s["max_ms"] >= bounds["max_cycles"] * 1e3 * cycle:
            problems.append(f"{name}: gap of {s['max_ms']:.1f} ms")
    if phase.name == "replay":
        # against the recorded schedule: the lag of each frame behind its log time
        rec = Capture.read(vcan.plant_log)
        t, _, _ = phase.capture.plant()
        lag = (t - t[0]) - (rec.t - rec.t[0])
        lag -= lag.min()
        figures["schedule_lag_ms"] = {"p50": round(1e3 * float(np.median(lag)), 3),
                                      "p99": round(1e3 * float(np.percentile(lag, 99)), 3),
                                      "max": round(1e3 * float(lag.max()), 3)}
    assert not problems, f"{vcan.mode} {phase.name}: {problems}; stats {figures}"


_DECODED = re.compile(r"^(.*?)\s+::\s+(\w+)\((.*)\)$")
_SIGNAL = re.compile(r"(\w+): ([^,]+)")


def _cantools_cli(capture: Path) -> list[tuple]:
    """`python -m cantools decode --single-line dbc/powertrain.dbc < capture`, the real CLI, parsed:
    [(timestamp or None, message name, {signal: number})] in capture order."""
    db = dbc.load()
    with open(capture, "rb") as f:
        r = subprocess.run([sys.executable, "-m", "cantools", "decode", "--single-line",
                            str(ROOT / "dbc" / "powertrain.dbc")], stdin=f, capture_output=True,
                           text=True, cwd=ROOT, timeout=300)
    assert r.returncode == 0, r.stderr
    out = []
    for line in r.stdout.splitlines():
        m = _DECODED.match(line)
        assert m, f"cantools did not decode: {line!r}"
        head, name = m.group(1).strip(), m.group(2)
        message = db.get_message_by_name(name)
        values = {}
        for sig, text in _SIGNAL.findall(m.group(3)):
            try:
                values[sig] = float(text.split()[0])
            except ValueError:                # a choice name (e.g. FuelInjection: On)
                choices = message.get_signal_by_name(sig).choices or {}
                values[sig] = float(next(k for k, v in choices.items() if str(v) == text.strip()))
        t = float(head[1:head.index(")")]) if head.startswith("(") else None
        out.append((t, name, values))
    return out


def test_cantools_cli_and_tools_decode_agree(phase, tmp_path):
    capture = phase.capture.path
    decoded = _cantools_cli(capture)
    assert len(decoded) == phase.capture.t.size, "cantools decode skipped lines"
    cli: dict = {}
    for t, name, values in decoded:
        cli.setdefault(name, []).append((t, values))
    out = tmp_path / "decoded"
    r = subprocess.run([sys.executable, "-m", "tools.decode", str(capture), "--dbc",
                        str(ROOT / "dbc" / "powertrain.dbc"), "--out", str(out), "-q"],
                       cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    ours = {}
    for path in out.glob("*.csv"):
        with open(path, newline="") as f:
            ours[path.stem] = list(csv.DictReader(f))
    assert set(ours) == set(cli), (sorted(ours), sorted(cli))
    for name, frames in cli.items():
        rows = ours[name]
        assert len(rows) == len(frames), f"{name}: tools.decode {len(rows)} rows, cantools {len(frames)}"
        for (t, values), row in zip(frames, rows):
            assert float(row["timestamp"]) == pytest.approx(t, abs=1e-6)
            for sig, v in values.items():
                assert float(row[sig]) == pytest.approx(v, rel=1e-9, abs=1e-9), (name, sig, t)
    for name in ("EngineData", "IsgData", "PlantTruth", "EcuTorqueEstimate", "EcuStatus", *RESULT_MESSAGES):
        assert name in cli, f"no {name} in the capture"


def test_plain_candump_piped_into_cantools_decode(phase):
    """The rig's third terminal, `candump vcan0 | cantools decode dbc/powertrain.dbc`: a plain
    candump (no -L) run beside the capture decodes to the same frames in the same order."""
    plain = phase.capture.path.with_name(f"{phase.name}.candump.txt")
    got = [(name, values) for _, name, values in _cantools_cli(plain)]
    want = [(name, values) for _, name, values in _cantools_cli(phase.capture.path)]
    assert len(got) == len(want), f"plain candump {len(got)} frames, candump -L {len(want)}"
    assert got == want


def test_ecu_result_frames_carry_its_report(phase):
    db = dbc.load()
    report = phase.report
    decoded = {}
    for name in RESULT_MESSAGES:
        message = db.get_message_by_name(name)
        t, data = phase.capture.of(message.frame_id)
        assert len(t) == 1, f"{name}: {len(t)} frames in the capture, want 1"
        decoded[name] = message.decode(bytes(data[0]), decode_choices=False)
        assert decoded[name]["StartId"] == report["start_id"] % 64
        assert t[0] > report["t_end"], f"{name} sent before the start ended"
    assert report["params_accepted"] and decoded[dbc.ECU_LEARNED_PARAMS_1]["ParamsAccepted"] == 1
    want = {dbc.ECU_RESONANCE: {"ResonanceFrequency": report["resonance_frequency_hz"],
                                "ResonanceAmplitude": report["resonance_amplitude_nm"],
                                "NaturalFrequency": report["natural_frequency_hz"],
                                "DampingRatio": report["damping_ratio"]},
            dbc.ECU_RESONANCE_BAND: {"FrequencyBandLow": report["band_hz"][0],
                                     "FrequencyBandHigh": report["band_hz"][1]},
            dbc.ECU_LEARNED_PARAMS_1: {"Keq": report["keq"], "GearRatio": report["gear_ratio"]},
            dbc.ECU_LEARNED_PARAMS_2: {"InertiaIsg": report["inertia_isg"], "InertiaIce": report["inertia_ice"]}}
    for name, signals in want.items():
        message = db.get_message_by_name(name)
        for sig, value in signals.items():
            scale = message.get_signal_by_name(sig).scale
            assert abs(decoded[name][sig] - value) <= 0.5 * scale + 1e-9, (name, sig, decoded[name][sig], value)
    # physically right: the 6-DOF plant's first torsional mode (as tests/test_e2e.py)
    from plant.model import drivetrain_mode
    from plant.params import Drivetrain
    f_n = drivetrain_mode(Drivetrain()).natural_frequency_hz
    assert abs(report["resonance_frequency_hz"] / f_n - 1) < 0.02
    # the ECU's periodic frames are there too
    t_est, _ = phase.capture.of(db.get_message_by_name(dbc.ECU_TORQUE_ESTIMATE).frame_id)
    t_status, _ = phase.capture.of(db.get_message_by_name(dbc.ECU_STATUS).frame_id)
    assert t_est.size > 10 and t_status.size > 2


def test_ecu_read_every_input_frame(phase, vcan):
    assert not phase.kind("fault") and not phase.kind("start_aborted"), phase.events
    stopped = phase.kind("stopped")
    assert stopped, phase.events
    s = stopped[0]
    frames = s["frames"]
    assert frames["lost_frames"] == 0 and frames["rejected_total"] == 0, frames
    t_in = np.concatenate([phase.capture.of(PLANT_IDS[n])[0] for n in ("EngineData", "IsgData")])
    t_end = phase.report["t_end"]
    assert (t_in <= t_end + TS_TOL).sum() <= frames["accepted"] <= t_in.size, (frames, t_in.size)
    vcan.figures.setdefault("ecu_" + phase.name, {}).update(
        ready_s=phase.info.get("ecu_ready_s"), ticks=s["ticks"], overruns=s["overruns"],
        tick_ms_p50=s["tick_ms_p50"], tick_ms_p99=s["tick_ms_p99"], tick_ms_max=s["tick_ms_max"],
        accepted=frames["accepted"], analysis_ms=phase.report["analysis_ms"])


def test_offline_analysis_of_the_capture_reproduces_the_live_ecu(phase, vcan, tmp_path):
    live = phase.report
    offline = offline_reports(phase.capture.path)
    assert len(offline) >= 1, "offline analysis of the capture found no start"
    stopped = phase.kind("stopped")
    hint = _stall_hint(stopped[0]["tick_ms_max"] if stopped else None)
    try:
        diff = compare_reports(live, offline[0])
    except AssertionError as exc:
        raise AssertionError(f"{exc}{hint}") from None
    vcan.figures.setdefault("live_vs_offline_" + phase.name, {}).update(
        pipeline_max_rel=diff["max_rel"], pipeline_worst=diff["worst"], pipeline_dt_s=diff["dt_s"],
        resonance_hz={"live": live["resonance_frequency_hz"], "offline": offline[0]["resonance_frequency_hz"]})
    assert diff["max_rel"] <= REL_TOL, f"{diff}{hint}"
    assert max(diff["dt_s"].values()) <= TS_TOL, f"{diff}{hint}"
    cli = analyze_cli_reports(phase.capture.path, tmp_path)
    if cli is not None:
        diff = compare_reports(live, cli[0])
        vcan.figures["live_vs_offline_" + phase.name].update(analyze_cli_max_rel=diff["max_rel"])
        assert diff["max_rel"] <= REL_TOL and max(diff["dt_s"].values()) <= TS_TOL, diff


def test_replayed_start_equals_offline_analysis_of_the_recorded_log(vcan):
    """The ECU on replayed frames (late ticks, kernel timestamps) ≈ the recorded log's analysis.

    Same frames, but the replay's timestamps jitter around the log's exact 10 ms grid, and the
    start detector's durations (rest hold, settle time after firing) are measured in frame
    timestamps: the window may end one sample later or earlier (measured: 118 vs 117 samples)
    and the estimator is reset at another rest sample.  That moves the results by ~4e-6
    (measured); REPLAY_REL_TOL = 1e-4 is far below the analysis' own accuracy tolerances
    (0.5 % learning, 2 % resonance) and far above that.
    """
    if "replay" not in vcan.phases:
        pytest.skip("no replay phase in this run")
    phase = vcan.phases["replay"]
    offline = offline_reports(vcan.plant_log)
    assert len(offline) == 1, offline
    live = phase.report
    t_cap, _, _ = phase.capture.plant()
    rec = Capture.read(vcan.plant_log)
    lag = (t_cap - t_cap[0]) - (rec.t - rec.t[0])
    offset = t_cap[0] - rec.t[0]
    diff = compare_reports(live, offline[0], t_offset=offset, exact=("start_id", "params_accepted", "reasons"))
    d_samples = live["samples"] - offline[0]["samples"]
    vcan.figures.setdefault("replay_vs_recorded_log", {}).update(
        max_rel=diff["max_rel"], worst=diff["worst"], dt_s=diff["dt_s"], samples_live=live["samples"],
        samples_log=offline[0]["samples"], overruns=phase.kind("stopped")[0]["overruns"])
    assert abs(d_samples) <= REPLAY_MAX_SAMPLES, (live["samples"], offline[0]["samples"])
    assert diff["max_rel"] <= REPLAY_REL_TOL, diff
    # window start/end are frame times: off by the replay's timing error (+ a moved end sample)
    cycle = dbc.cycle_time_s(dbc.load(), dbc.ISG_DATA)
    bound = float(np.max(np.abs(lag))) + abs(d_samples) * cycle + TS_TOL
    assert max(diff["dt_s"].values()) <= bound, (diff, bound)
