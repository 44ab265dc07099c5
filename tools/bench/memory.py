"""Memory of a long-lived ECU for tools.bench: peak RSS over many engine starts.

A fresh interpreter (so that nothing else this run did is in its RSS) feeds an in-process
EcuPipeline, exactly as the live ECU configures it, the samples of one simulated start
(plant.simulate: rest, crank, fire, idle, stop) again and again on a running clock, and reads
its peak RSS (VmHWM; getrusage's ru_maxrss would start at the forking process's peak) and its
current RSS (/proc/self/statm) after the 10th start and after the last.  The target
(issue 17): the peak after 1,000 starts within 2 MB of the peak after 10.  Each start is
analysed and learned from as live; the retained reports are the pipeline's ring
(EcuPipeline.keep_reports); with keep_reports=None (every report kept, as tools.analyze does
for a log) the same run grows by the reports' size.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys

FIRST_CHECKPOINT = 10


def start_block():
    """The estimator's samples of one start (engine at rest before and after), 10 ms cycle."""
    import math

    from plant.params import PlantParams
    from plant.simulate import simulate

    rad = math.pi / 30
    return [(s.t, s.engine_speed_rpm * rad, s.isg_speed_rpm * rad, s.isg_torque_nm, bool(s.fuel_injection))
            for s in simulate(PlantParams(), starts=1, idle_s=1.0, cycle_s=0.01, initial_rest_s=0.4)]


def run_starts(starts: int, keep_reports: int | None = 16) -> dict:
    """In this process: feed `starts` starts; peak RSS (MB) after FIRST_CHECKPOINT and at the end."""
    import gc
    import time

    from ecu.pipeline import EcuPipeline
    from ecu.sample import Sample

    block = start_block()
    span = block[-1][0] - block[0][0] + 0.01
    pipe = EcuPipeline(keep_reports=keep_reports)
    pipe.set_input_cycle(0.01)
    page_mb = os.sysconf("SC_PAGE_SIZE") / 2.0 ** 20

    def peak():                 # VmHWM (MB): getrusage's ru_maxrss keeps the parent's peak across exec
        with open("/proc/self/status") as f:
            return next(int(line.split()[1]) for line in f if line.startswith("VmHWM:")) / 1024.0

    def now():                  # the current RSS (MB): a transient peak at set-up cannot hide growth
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * page_mb

    seq, reports, at_first, now_first = 0, 0, None, None
    t0 = time.perf_counter()
    for k in range(starts):
        off = k * span
        for t, e, i, torque, fuel in block:
            seq += 1
            events = pipe.feed(Sample(t + off, 0.01, e, i, torque, fuel, seq, cycle=0.01))
            reports += sum(1 for ev in events if type(ev).__name__ == "StartReport")
        if k + 1 == FIRST_CHECKPOINT:
            gc.collect()
            at_first, now_first = peak(), now()
    gc.collect()
    end, now_end = peak(), now()
    return {"starts": starts, "reports": reports, "retained_reports": len(pipe.reports),
            "keep_reports": keep_reports, "peak_rss_mb_after_10": round(at_first, 2) if at_first else None,
            "peak_rss_mb_at_end": round(end, 2),
            "growth_mb": round(end - at_first, 2) if at_first else None,
            "rss_growth_mb": round(now_end - now_first, 2) if now_first else None,
            "growth_kb_per_start": round(1024 * (end - at_first) / (starts - FIRST_CHECKPOINT), 2)
            if at_first and starts > FIRST_CHECKPOINT else None,
            "wall_s": round(time.perf_counter() - t0, 1)}


def rss_over_starts(starts: int, keep_reports: int | None = 16) -> dict:
    """run_starts in a fresh interpreter (OPENBLAS_NUM_THREADS=1, as python -m ecu)."""
    from tools.rig.procs import ROOT

    env = {**os.environ, "PYTHONPATH": str(ROOT), "OPENBLAS_NUM_THREADS": "1"}
    code = ("import json, sys; from tools.bench.memory import run_starts; "
            f"print(json.dumps(run_starts({int(starts)}, {keep_reports!r})))")
    res = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=env, capture_output=True, text=True,
                         timeout=3600)
    if res.returncode != 0:
        raise RuntimeError(res.stderr.strip().splitlines()[-1] if res.stderr.strip() else f"exit {res.returncode}")
    return json.loads(res.stdout.strip().splitlines()[-1])
