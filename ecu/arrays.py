"""The estimator on arrays: the same EcuPipeline that the ECU runs, fed from numpy arrays.

Pure (no I/O, no bus): for a notebook or a simulation, where the signals are already arrays
on one uniform clock.  Units are the estimator's own: rad/s, N·m, s.
"""
from __future__ import annotations

import math

import numpy as np

from .analysis import AnalysisConfig
from .model import DrivetrainModel
from .pipeline import EcuPipeline, StartReport
from .sample import Sample


def _column(name: str, values, n: int) -> np.ndarray:
    a = np.asarray(values, dtype=float)
    if a.shape != (n,):
        raise ValueError(f"{name}: expected {n} values like t, got shape {a.shape}")
    return a


def analyse_arrays(t, engine_speed, motor_speed, motor_torque, model: DrivetrainModel | None = None,
                   fuel_injection=None, config: AnalysisConfig | None = None, *,
                   learn: bool = True) -> list[StartReport]:
    """Run the ECU's estimator (ESKF, start detection, CWT, learning) on sampled signals.

    t: sample times (s), uniform (each interval within 1 % of the median one); engine_speed and
    motor_speed: the speeds as means over each interval ending at t (rad/s, motor side of the
    gear as on the bus); motor_torque: the ISG's applied torque (N·m, mean over the interval);
    fuel_injection: optional booleans (else the pipeline infers firing from the speed).  A NaN
    speed is a lost sample of that channel (both NaN: the sample is skipped), as in the ECU.
    model: the nominal observer model (default DrivetrainModel()); config: the AnalysisConfig;
    learn: switch to accepted learned parameters after each start, as the ECU does.

    Returns the StartReport of every complete start, in order (``.to_dict()`` is the
    tools.analyze --json entry without ``source``).  Raises ValueError for bad arrays."""
    t = np.asarray(t, dtype=float)
    if t.ndim != 1 or t.size < 2 or not np.all(np.isfinite(t)):
        raise ValueError("t: expected a 1-D array of at least 2 finite sample times (s)")
    n = t.size
    engine, isg, torque = (_column(k, v, n) for k, v in (("engine_speed", engine_speed),
                                                         ("motor_speed", motor_speed),
                                                         ("motor_torque", motor_torque)))
    fuel = None if fuel_injection is None else np.asarray(fuel_injection, dtype=bool)
    if fuel is not None and fuel.shape != (n,):
        raise ValueError(f"fuel_injection: expected {n} values like t, got shape {fuel.shape}")
    steps = np.diff(t)
    cycle = round(float(np.median(steps)), 9)     # 0.01, not the 0.0099999… that sums of t give
    if not cycle > 0 or np.max(np.abs(steps / cycle - 1.0)) > 0.01:
        raise ValueError("t: the samples must be uniform in time (increasing, equal intervals within 1 %)")
    pipe = EcuPipeline(model=model or DrivetrainModel(), analysis_config=config or AnalysisConfig(),
                       learn=learn, keep_reports=None)
    pipe.set_input_cycle(cycle)
    lost_e, lost_i = ~np.isfinite(engine), ~(np.isfinite(isg) & np.isfinite(torque))
    prev = None
    for k in range(n):
        if lost_e[k] and lost_i[k]:
            continue
        steps_since = 1 if prev is None else k - prev
        prev = k
        pipe.feed(Sample(float(t[k]), steps_since * cycle, float(engine[k]),
                         math.nan if lost_i[k] else float(isg[k]), math.nan if lost_i[k] else float(torque[k]),
                         None if fuel is None else bool(fuel[k]), k, cycle=cycle))
    return list(pipe.reports)
