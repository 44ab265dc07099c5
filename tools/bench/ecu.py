"""In-process ECU figures for tools.bench: tick cost per input cycle, post-start analysis, CWT.

The ECU service runs exactly as ``python -m ecu`` does, tick by tick, on the in-process bus
(tools.rig.replay_bus) that hands it the plant's pre-encoded frames (plant.simulate + its CAN
encoder) of each 20 ms of simulated time; per tick the thread's CPU time (``time.thread_time``),
the process's CPU time (``time.process_time``: all threads, BLAS workers included) and the wall
time are taken.  The post-start analyses of those runs are captured (ecu.pipeline.analyse wrapped)
and timed again on their real windows.
"""
from __future__ import annotations

import time

import numpy as np

from tools.rig.replay_bus import ReplayBus


def pct(values, q: float):
    """q-quantile (0..1) of values, nearest rank; None for no values."""
    v = np.sort(np.asarray(values, dtype=float))
    return float(v[min(v.size - 1, int(q * v.size))]) if v.size else None


def stats_ms(seconds) -> dict:
    return {"p50": _ms(pct(seconds, 0.5)), "p99": _ms(pct(seconds, 0.99)),
            "max": _ms(pct(seconds, 1.0)), "n": len(seconds)}


def _ms(v):
    return None if v is None else round(1e3 * v, 4)


def plant_messages(cycle_s: float, starts: int, filler_per_cycle: int = 0):
    """can.Message frames of ``starts`` plant starts at ``cycle_s`` (timestamps = sim time),
    plus ``filler_per_cycle`` frames on an unrelated ID per cycle."""
    import can

    import dbc
    from plant.can_front import FrameEncoder
    from plant.params import PlantParams
    from plant.simulate import simulate

    enc = FrameEncoder(dbc.load())
    out = []
    for sample in simulate(PlantParams(), starts=starts, idle_s=1.0, cycle_s=cycle_s, initial_rest_s=0.2):
        out.extend(enc.encode(sample))
        for j in range(filler_per_cycle):
            out.append(can.Message(arbitration_id=0x0C0 + j % 8, is_extended_id=False,
                                   data=bytes(8), timestamp=sample.t))
    return out


def run_ticks(messages, cycle_s: float, tick_s: float = 0.02, capture=None, idle_s: float = 0.0):
    """Drive an EcuService tick by tick; returns per-tick (cpu s, wall s), reports, service.
    idle_s: sleep this long before each tick (as the live ECU does between its ticks)."""
    import ecu.pipeline
    from ecu.pipeline import EcuPipeline
    from ecu.service import EcuService

    analyse = ecu.pipeline.analyse
    if capture is not None:                      # keep the real start windows
        def wrapped(window, model, config):
            capture.append((window, model, config))
            return analyse(window, model, config)
        ecu.pipeline.analyse = wrapped
    try:
        bus = ReplayBus(record=False)
        service = EcuService(bus, EcuPipeline(cycle_s=cycle_s), tick_s=tick_s, emit=lambda e: None)
        service.decoder.cycle_s = cycle_s        # as a DBC with this GenMsgCycleTime would say
        times = np.array([m.timestamp for m in messages])
        cpu, proc_cpu, wall, report = [], [], [], []
        end = float(times[-1]) + 2 * tick_s
        k, i = 1, 0
        while k * tick_s <= end:
            j = int(np.searchsorted(times, k * tick_s, side="right"))
            bus.feed(messages[i:j])
            i = j
            before = service.reports
            if idle_s:
                time.sleep(idle_s)
            c0, p0, w0 = time.thread_time(), time.process_time(), time.perf_counter()
            service.tick(k * tick_s)
            cpu.append(time.thread_time() - c0)
            proc_cpu.append(time.process_time() - p0)
            wall.append(time.perf_counter() - w0)
            report.append(service.reports > before)
            k += 1
    finally:
        ecu.pipeline.analyse = analyse
    service.report_ticks = np.array(report, bool)
    service.tick_process_cpu = np.array(proc_cpu)       # all threads' CPU per tick
    return np.array(cpu), np.array(wall), service


def tick_costs(cycles_ms=(20.0, 10.0, 1.0), starts: int = 2, capture=None) -> dict:
    """Tick CPU/wall cost per input cycle (ms), with overruns (wall > tick) and reports."""
    out = {}
    for cycle_ms in cycles_ms:
        msgs = plant_messages(cycle_ms / 1000.0, starts)
        cpu, wall, svc = run_ticks(msgs, cycle_ms / 1000.0, capture=capture if cycle_ms == 10.0 else None)
        rep = svc.report_ticks
        out[f"{cycle_ms:g}ms"] = {"cycle_ms": cycle_ms, "frames": len(msgs), "ticks": int(cpu.size),
                                  "cpu_ms": stats_ms(cpu), "process_cpu_ms": stats_ms(svc.tick_process_cpu),
                                  "wall_ms": stats_ms(wall),
                                  "cpu_ms_without_report_ticks": stats_ms(cpu[~rep]),
                                  "report_tick_cpu_ms": [round(1e3 * c, 3) for c in cpu[rep]],
                                  "overruns": int((wall > 0.02).sum()), "reports": svc.reports,
                                  "rejected": int(svc.decoder.rejected_total)}
    return out


def tick_spread(runs: list[dict]) -> dict:
    """Per input cycle, min / median / max over repeated tick_costs runs of each run's p99
    (thread CPU, process CPU, wall)."""
    out = {}
    for cyc in runs[0]:
        spread = {"runs": len(runs)}
        for key in ("cpu_ms", "process_cpu_ms", "wall_ms"):
            v = sorted(run[cyc][key]["p99"] for run in runs)
            spread[key + "_p99"] = {"min": v[0], "median": round(float(np.median(v)), 4), "max": v[-1]}
        out[cyc] = spread
    return out


def wake_penalty(starts: int = 1, cycle_s: float = 0.01, idle_s: float = 0.018) -> dict:
    """The same in-process ticks (10 ms input) back to back and with the live ECU's sleep before
    each (idle_s, the 20 ms period less a tick): what waking from a sleep costs the tick's CPU on
    this machine (caches and TLB refilled, a VM's vCPU rescheduled) — the part of a live tick's
    cost beyond the in-process figure that is not the bus."""
    messages = plant_messages(cycle_s, starts)
    hot, _, _ = run_ticks(messages, cycle_s)
    cold, _, _ = run_ticks(messages, cycle_s, idle_s=idle_s)
    hot_ms, cold_ms = stats_ms(hot), stats_ms(cold)
    return {"input_ms": 1e3 * cycle_s, "idle_ms": 1e3 * idle_s, "ticks": int(len(hot)),
            "back_to_back_ms": hot_ms, "after_sleep_ms": cold_ms,
            "ratio_p50": round(cold_ms["p50"] / hot_ms["p50"], 2) if hot_ms["p50"] else None,
            "ratio_p99": round(cold_ms["p99"] / hot_ms["p99"], 2) if hot_ms["p99"] else None}


def filler_capacity(n: int = 20000) -> dict:
    """CPU per received frame on an unrelated ID (fake bus: recv + validation), and the input
    rate at which it would fill a 20 ms tick next to the plant's own cost (10 ms input)."""
    import can

    base, _, _ = run_ticks(plant_messages(0.01, 1), 0.01)
    filler = [can.Message(arbitration_id=0x0C0, is_extended_id=False, data=bytes(8), timestamp=0.0)
              for _ in range(n)]
    from ecu.pipeline import EcuPipeline
    from ecu.service import EcuService
    bus = ReplayBus(record=False)
    service = EcuService(bus, EcuPipeline(cycle_s=0.01), emit=lambda e: None)
    best = float("inf")
    for _ in range(3):
        bus.feed(filler)
        c0 = time.thread_time()
        service.tick(0.0)
        best = min(best, time.thread_time() - c0)
    per_frame = best / n
    base_tick = float(np.median(base))
    return {"filler_us_per_frame": round(1e6 * per_frame, 3), "base_tick_ms": round(1e3 * base_tick, 3),
            "capacity_frames_per_s": int((0.02 - base_tick) / per_frame / 0.02)}


def analysis_times(captured, repeat: int = 20) -> dict:
    """ecu.analysis.analyse on real start windows, repeated."""
    from ecu.analysis import analyse

    if not captured:
        return {"error": "no start window captured"}
    times = []
    for window, model, config in captured:
        for _ in range(repeat):
            t0 = time.perf_counter()
            analyse(window, model, config)
            times.append(time.perf_counter() - t0)
    window = captured[0][0]
    return {**stats_ms(times), "windows": len(captured), "samples": int(window.t.size),
            "rate_hz": round(1.0 / window.ts, 3)}


def cwt_comparison(captured, repeat: int = 200) -> dict:
    """ecu.cwt.cwt (FFT, cached filter bank) vs pywt.cwt(method='fft') on the same windows."""
    import pywt

    from ecu import cwt

    window = captured[0][0] if captured else None
    fs = 1.0 / window.ts if window is not None else 100.0
    full = window.damper_torque if window is not None else np.sin(np.arange(300) * 0.9)
    out = {}
    for name, x in (("50_samples", full[:50]), (f"start_window_{full.size}_samples", full)):
        f_max = min(40.0, 0.74 * fs / 2)
        _, freqs = cwt.cwt(x, fs, 15, 5.0, f_max)
        scales = pywt.frequency2scale("cmor1.5-1.0", freqs / fs)
        ours = _timeit(lambda: cwt.cwt(x, fs, 15, 5.0, f_max), repeat)
        theirs = _timeit(lambda: pywt.cwt(x, scales, "cmor1.5-1.0", sampling_period=1 / fs, method="fft"),
                         max(10, repeat // 10))
        out[name] = {"samples": int(x.size), "scales": int(freqs.size), "ecu_cwt_ms": ours,
                     "pywt_cwt_fft_ms": theirs, "speedup": round(theirs / max(ours, 1e-9), 1)}
    return out


def _timeit(fn, repeat: int) -> float:
    fn()
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return round(1e3 * float(np.median(times)), 4)


def plant_speed(starts: int = 3) -> dict:
    """Simulated seconds per wall second of plant.simulate at the default step (0.5 ms): the
    set-up until the first sample (matrix exponentials of all regimes) apart from the run."""
    from plant.params import PlantParams
    from plant.simulate import DEFAULT_STEP_S, simulate

    t0 = time.perf_counter()
    gen = simulate(PlantParams(), starts=starts, idle_s=1.0, cycle_s=0.01)
    first = next(gen)
    t1 = time.perf_counter()
    last = first
    for last in gen:
        pass
    t2 = time.perf_counter()
    sim = last.t - first.t
    return {"simulated_s": round(last.t, 3), "setup_s": round(t1 - t0, 3), "run_wall_s": round(t2 - t1, 3),
            "step_ms": DEFAULT_STEP_S * 1e3, "x_realtime": round(sim / (t2 - t1), 1),
            "x_realtime_with_setup": round(last.t / (t2 - t0), 1)}


_SWITCH = """
import json, sys, time
from ecu.eskf import Eskf
from ecu.model import DrivetrainModel
m = DrivetrainModel()
e = Eskf(m)
e.warm(0.01)
cpu, proc = [], []
for i in range(5):
    e.set_model(m.with_learned(keq=m.keq * (1 + 1e-3 * (i + 1)), gear_ratio=m.gear_ratio,
                               inertia_isg=m.inertia_isg, inertia_ice=m.inertia_ice))
    c, p = time.thread_time(), time.process_time()
    e.warm(0.01)
    cpu.append(time.thread_time() - c)
    proc.append(time.process_time() - p)
print(json.dumps([sorted(cpu)[len(cpu) // 2], sorted(proc)[len(proc) // 2]]))
"""


def model_switch_cost() -> dict:
    """CPU of adopting a learned model in the ESKF (set_model + warm: scipy expm of every
    segment), which runs inside the report tick: with the BLAS threads numpy starts by
    default, and with OPENBLAS_NUM_THREADS=1 (subprocesses, same code); the median of the
    process's CPU (all threads: the BLAS workers' spinning counts) and of the calling thread's."""
    import json
    import os
    import subprocess
    import sys

    from tools.rig.procs import ROOT

    out = {}
    for label, threads in (("default_blas_threads", None), ("openblas_1_thread", "1")):
        env = {k: v for k, v in os.environ.items() if k not in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS")}
        env["PYTHONPATH"] = str(ROOT)
        if threads:
            env["OPENBLAS_NUM_THREADS"] = threads
        res = subprocess.run([sys.executable, "-c", _SWITCH], cwd=ROOT, env=env, capture_output=True,
                             text=True, timeout=120)
        thread, process = json.loads(res.stdout) if res.returncode == 0 else (None, None)
        out[label + "_ms"] = None if process is None else round(1e3 * process, 3)
        out[label + "_thread_ms"] = None if thread is None else round(1e3 * thread, 3)
    return out
