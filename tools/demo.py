"""python -m tools.demo — plant and ECU as two processes on a private bus; results vs truth.

Starts `python -m ecu` and `python -m plant` as separate OS processes on a fresh udp_multicast
group (or the bus you name), listens on the same bus, runs a few engine starts in real time and
prints, per start, what the ECU sent in its CAN frames next to the plant's truth:
* resonance frequency / amplitude / band: truth = the same CWT on the plant's true damper
  torque (PlantTruth.DamperTorqueTrue) over the ECU's start window;
* natural frequency and damping ratio: truth = the 6-DOF eigen-analysis (damper stage 2);
* Keq, i, J_ISG, J_ICE: truth = the eq.-6 reduction of the 6-DOF parameters (stage 2);
* damper-torque RMSE of EcuTorqueEstimate against PlantTruth over the window.
"""
from __future__ import annotations

import argparse
import json
import math
import subprocess
import sys
import time

import numpy as np

from tools.rig.procs import ROOT, BusCollector, Proc, bus_args, unique_group


def _describe(plant_params: str | None) -> dict:
    cmd = [sys.executable, "-m", "plant", "--describe"] + (["--params", plant_params] if plant_params else [])
    out = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, check=False)
    if out.returncode:
        raise RuntimeError(out.stderr.strip().splitlines()[-1] if out.stderr.strip() else "plant --describe failed")
    return json.loads(out.stdout)


class Listener:
    """A python-can bus on the demo's group with a BusCollector decoding every frame."""

    def __init__(self, interface: str, channel: str):
        import dbc
        from dbc.bus import open_bus

        self.bus = open_bus(argparse.Namespace(interface=interface, channel=channel))
        self.collector = BusCollector(self.bus, dbc.load())
        self.frames = self.collector.frames

    def start(self):
        self.collector.start()

    def close(self):
        self.collector.stop()
        self.bus.shutdown()


def _pct(value, truth):
    if value is None or truth is None or not math.isfinite(value) or not math.isfinite(truth) or truth == 0:
        return None
    return 100.0 * (value / truth - 1.0)


def evaluate(report: dict, frames: dict, describe: dict) -> dict:
    """Truth for one ECU report, and the values the ECU sent on the bus."""
    from ecu import cwt
    from ecu.analysis import AnalysisConfig

    t0, t1 = report["t_start"], report["t_end"]
    truth_rows = [(t, v) for t, v in frames.get("PlantTruth", []) if t0 - 1e-6 <= t <= t1 + 0.02]
    est_rows = [(t, v) for t, v in frames.get("EcuTorqueEstimate", []) if t0 <= t <= t1 + 0.02]
    truth = {"natural_frequency_hz": describe["drivetrain_mode"]["natural_frequency_hz"],
             "damping_ratio": describe["drivetrain_mode"]["damping_ratio"], **describe["reduced"]}
    if len(truth_rows) > 8:
        ts = np.array([t for t, _ in truth_rows])
        torque = np.array([v["DamperTorqueTrue"] for _, v in truth_rows])
        fs = 1.0 / float(np.median(np.diff(ts)))
        cfg = AnalysisConfig()
        res = cwt.find_resonance(torque, fs, cfg.voices_per_octave, f_min=cfg.f_min_hz,
                                 f_max=min(cfg.f_max_hz, 0.74 * fs / 2), detrend=cfg.detrend)
        truth.update(resonance_frequency_hz=res.frequency_hz, resonance_amplitude_nm=res.amplitude,
                     band_hz=list(res.band_hz), peak_damper_torque_nm=float(np.max(np.abs(torque))))
        if est_rows:
            # each estimate against the newest truth frame the ECU had when it estimated: the
            # ECU drains its input at the tick's deadline and sends SEND_OFFSET_S later
            from ecu.service import SEND_OFFSET_S
            te = np.array([t for t, _ in est_rows]) - SEND_OFFSET_S
            idx = np.clip(np.searchsorted(ts, te) - 1, 0, len(ts) - 1)
            err = np.array([v["DamperTorqueEst"] for _, v in est_rows]) - torque[idx]
            truth["damper_torque_rmse_nm"] = float(np.sqrt(np.mean(err ** 2)))
    sid = report["start_id"] % 64
    sent = {}
    for name in ("EcuResonance", "EcuResonanceBand", "EcuLearnedParams1", "EcuLearnedParams2"):
        rows = [v for t, v in frames.get(name, []) if int(v["StartId"]) == sid]
        if rows:
            sent.update(rows[-1])
    return {"truth": truth, "sent": sent}


def print_table(start: dict) -> None:
    sent, truth = dict(start["sent"]), start["truth"]
    for name in ("NaturalFrequency", "DampingRatio"):    # 0 on the bus = not available (DBC comment)
        if sent.get(name) == 0:
            sent[name] = None
    rows = [
        ("resonance frequency", "Hz", sent.get("ResonanceFrequency"), truth.get("resonance_frequency_hz")),
        ("resonance amplitude", "N·m", sent.get("ResonanceAmplitude"), truth.get("resonance_amplitude_nm")),
        ("band low", "Hz", sent.get("FrequencyBandLow"), (truth.get("band_hz") or [None])[0]),
        ("band high", "Hz", sent.get("FrequencyBandHigh"), (truth.get("band_hz") or [None, None])[1]),
        ("natural frequency", "Hz", sent.get("NaturalFrequency"), truth.get("natural_frequency_hz")),
        ("damping ratio", "", sent.get("DampingRatio"), truth.get("damping_ratio")),
        ("Keq", "N·m/rad", sent.get("Keq"), truth.get("keq")),
        ("gear ratio i", "", sent.get("GearRatio"), truth.get("gear_ratio")),
        ("J_ISG", "kg·m²", sent.get("InertiaIsg"), truth.get("inertia_isg")),
        ("J_ICE", "kg·m²", sent.get("InertiaIce"), truth.get("inertia_ice")),
    ]
    print(f"\nstart {start['start_id']}  window {start['t_end'] - start['t_start']:.2f} s  "
          f"params {'accepted' if start.get('params_accepted') else 'REJECTED'}"
          + (f"  ({'; '.join(start['reasons'])})" if start.get("reasons") else ""))
    print(f"  {'quantity':<22}{'unit':<9}{'ECU (CAN)':>12}{'truth':>12}{'error %':>10}")
    for name, unit, value, ref in rows:
        fmt = lambda v: "-" if v is None or (isinstance(v, float) and not math.isfinite(v)) else f"{v:.4f}"
        err = _pct(value, ref)
        print(f"  {name:<22}{unit:<9}{fmt(value):>12}{fmt(ref):>12}{'-' if err is None else f'{err:+.2f}':>10}")
    if "damper_torque_rmse_nm" in truth:
        peak = truth.get("peak_damper_torque_nm") or float("nan")
        print(f"  damper-torque RMSE {truth['damper_torque_rmse_nm']:.2f} N·m "
              f"({100 * truth['damper_torque_rmse_nm'] / peak:.2f} % of the {peak:.0f} N·m peak)")


# python-can interfaces whose bus lives inside one process: the plant and the ECU, two processes,
# would each have a bus of their own (python-can's virtual bus: "only within one process")
IN_PROCESS_INTERFACES = ("virtual",)


def build_parser() -> argparse.ArgumentParser:
    from dbc.cli import prog
    p = argparse.ArgumentParser(prog=prog("tools.demo"), description=__doc__.splitlines()[0])
    p.add_argument("--starts", type=int, default=3)
    p.add_argument("--idle", type=float, default=0.8, help="idle time after each start (s)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--plant-params", metavar="PATH")
    p.add_argument("--ecu-params", metavar="PATH", help="nominal ECU model (e.g. 20 %% off)")
    p.add_argument("-i", "--interface", default="udp_multicast")
    p.add_argument("-c", "--channel", help="default: a fresh private udp_multicast group")
    p.add_argument("--json", metavar="PATH", help="write the results (tools.analyze schema + truth)")
    p.add_argument("--timeout", type=float, default=60.0, help="seconds to wait for the starts (default 60)")
    return p


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    if args.starts < 1:
        print("error: --starts must be ≥ 1", file=sys.stderr)
        return 2
    if args.interface in IN_PROCESS_INTERFACES:
        print(f"error: -i {args.interface}: python-can's {args.interface} bus does not cross processes, and the "
              f"demo runs the plant and the ECU as two processes; use udp_multicast (the default) or "
              f"-i socketcan -c vcan0", file=sys.stderr)
        return 2
    channel = args.channel or unique_group()
    try:
        describe = _describe(args.plant_params)
        listener = Listener(args.interface, channel)
    except Exception as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    listener.start()
    ecu_args = ["ecu", *bus_args(args.interface, channel), "--max-starts", str(args.starts)]
    if args.ecu_params:
        ecu_args += ["--params", args.ecu_params]
    ecu = Proc("ecu", ecu_args)
    plant = None
    try:
        ecu.wait_for("ready", 30)
        plant_args = ["plant", *bus_args(args.interface, channel), "--starts", str(args.starts),
                      "--idle", str(args.idle), "--seed", str(args.seed), "--initial-rest", "0.3"]
        if args.plant_params:
            plant_args += ["--params", args.plant_params]
        plant = Proc("plant", plant_args)
        print(f"plant and ECU running on {args.interface} {channel}: {args.starts} engine start(s) …", flush=True)
        deadline = time.monotonic() + args.timeout
        while len(ecu.of_kind("report")) + len(ecu.of_kind("start_aborted")) < args.starts:
            if time.monotonic() > deadline or (plant.popen.poll() is not None and ecu.popen.poll() is not None):
                break
            time.sleep(0.1)
        time.sleep(0.1)
    except (TimeoutError, RuntimeError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    finally:
        for proc in (plant, ecu):
            if proc is not None:
                proc.stop()
        listener.close()
    reports = ecu.of_kind("report")
    starts = []
    for report in reports:
        start = {k: v for k, v in report.items() if k != "event"}
        start.update(evaluate(report, listener.frames, describe))
        starts.append(start)
        print_table(start)
    for aborted in ecu.of_kind("start_aborted"):
        print(f"\nstart {aborted['start_id']} aborted: {aborted['reason']}")
    stopped = ecu.of_kind("stopped")
    frames = stopped[-1]["frames"] if stopped else {}
    if args.json:
        with open(args.json, "w", encoding="utf-8") as fh:
            json.dump({"starts": starts, "frames": frames}, fh, indent=1)
    if stopped:
        s = stopped[-1]
        print(f"\nECU: {s['ticks']} ticks, {s['overruns']} overruns, tick p99 {s['tick_ms_p99']:.2f} ms, "
              f"frames accepted {frames.get('accepted')}, rejected {frames.get('rejected_total')}")
    if len(reports) < args.starts:
        why = (f"the ECU accepted {frames.get('accepted', 0)} input frames" if stopped else "the ECU did not stop")
        print(f"error: the ECU reported {len(reports)} of {args.starts} start(s) within --timeout "
              f"{args.timeout:g} s ({why})", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
