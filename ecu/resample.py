"""Put independently sampled CAN signals on one sample clock.  Pure numerics, no I/O.

A vehicle's senders sample on their own clocks: the engine ECU every 10 ms at one phase, the
motor controller every 5 ms at another, and each frame reaches the log 0.15-2 ms after its
sample.  The estimator's equations (ecu.learning, ecu.eskf) relate the *same* interval of both
shafts: an engine angle taken 2 ms off the ISG's at 800 rpm (84 rad/s) is a twist error of
0.17 rad, while the whole twist of a start is ~0.5 rad.  Holding each signal's latest value on
the motor torque's clock (what tools.analyze did first) made every learned Keq of the
independent simulator's logs 20-90 % low and the gear ratio 2-5 % off (shared/foreign-sim,
28 starts, informed mode: 4 accepted, 2 of them wrong).

What a signal is, decides how it moves to another clock:

* ``"mean"``: the mean over the sender's period ending at its sample instant (a speed from a
  tooth count: angle increment / period).  Its cumulative sum is the shaft angle at the sample
  instants; the angle is interpolated (cubic spline, exact at the knots) to the target instants
  and differenced: the target's interval means.
* ``"point"``: the value at the sample instant (a torque set-point or a current reading).
  Interpolated by a cubic spline and integrated over each target interval: the target's
  interval means (what the model's ZOH input and the learning's kernel expect).

Sample instants come from the frames' timestamps: a regular grid fitted to them (the period
from the frames, the sequence number counted across lost frames), its phase at the *lower*
envelope of the timestamps' residuals (a frame can be late, through arbitration and a busy
sender, never early): the sample instant plus the sender's shortest latency.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

KINDS = ("mean", "point")
LATENCY_QUANTILE = 0.05     # lower envelope of the timestamps' residuals (see module doc)


@dataclass(frozen=True)
class Grid:
    """A sender's sample clock: instants t0 + period·seq (s), seq counted across lost frames."""
    t0: float
    period: float
    seq: np.ndarray          # int, one per frame
    jitter_s: float          # spread of the timestamps about the grid (90 % range)

    @property
    def instants(self) -> np.ndarray:
        return self.t0 + self.period * self.seq


def fit_grid(timestamps, period: float | None = None) -> Grid:
    """The sample grid behind a message's frame timestamps (s, ascending).

    period: the sender's cycle (default: the median interval).  seq[j] = seq[j−1] +
    round(Δt/period), so a lost frame leaves a hole and a slow drift of the sender's clock
    against the logger's does not accumulate into a wrong count.  The period is then the
    least-squares slope of t over seq, the phase the LATENCY_QUANTILE of the residuals."""
    t = np.asarray(timestamps, float)
    if t.size < 2:
        raise ValueError("a sample clock needs at least two frames")
    d = np.diff(t)
    if period is None:
        period = float(np.median(d))
    if not period > 0:
        raise ValueError("the frames' timestamps do not advance")
    seq = np.r_[0, np.cumsum(np.maximum(np.rint(d / period), 1))].astype(np.int64)
    slope, intercept = np.polyfit(seq.astype(float), t, 1)
    resid = t - (intercept + slope * seq)
    lo, hi = np.quantile(resid, [LATENCY_QUANTILE, 1 - LATENCY_QUANTILE])
    return Grid(float(intercept + lo), float(slope), seq, float(hi - lo))


def _spline(x, y):
    from scipy.interpolate import CubicSpline
    return CubicSpline(x, y, bc_type="not-a-knot" if len(x) > 3 else "natural")


def _runs(ok: np.ndarray):
    """(start, stop) index pairs of the contiguous True runs."""
    edges = np.flatnonzero(np.diff(np.r_[0, ok.astype(np.int8), 0]))
    return list(zip(edges[::2], edges[1::2]))


def to_clock(grid: Grid, values, kind: str, target: np.ndarray, target_period: float) -> np.ndarray:
    """Interval means over (target[k] − target_period, target[k]] of a signal sampled on grid.

    values: one per frame (NaN: not usable, e.g. out of range).  Target intervals that reach
    outside a run of consecutive valid samples (lost frames, the log's ends) are NaN: their
    value is not known, and the estimator treats them as lost samples."""
    if kind not in KINDS:
        raise ValueError(f"sampling kind must be one of {', '.join(KINDS)}, got {kind!r}")
    v = np.asarray(values, float)
    target = np.asarray(target, float)
    out = np.full(target.size, np.nan)
    inst = grid.instants
    # runs of consecutive (no hole in seq), valid samples; each is interpolated on its own
    cont = np.r_[False, np.diff(grid.seq) == 1]
    ok = np.isfinite(v)
    for lo, hi in _runs(ok):
        cuts = [lo, *(lo + 1 + np.flatnonzero(~cont[lo + 1:hi])), hi]
        for a, b in zip(cuts[:-1], cuts[1:]):
            if kind == "mean":
                if b - a < 2:
                    continue
                # knots: the angle at the start of the first interval and at every instant after it
                x = np.r_[inst[a] - grid.period, inst[a:b]]
                f = _spline(x, np.r_[0.0, np.cumsum(v[a:b]) * grid.period])
            else:
                if b - a < 3:
                    continue
                x = inst[a:b]
                f = _spline(x, v[a:b]).antiderivative()
            inside = (target - target_period >= x[0] - 1e-9) & (target <= x[-1] + 1e-9)
            tk = target[inside]
            out[inside] = (f(tk) - f(tk - target_period)) / target_period
    return out


def latest_at(instants, values, target, max_age: float) -> np.ndarray:
    """At each target instant the latest value stamped at or before it (instants ascending), NaN
    where there is none or it is older than max_age s."""
    inst, v, target = (np.asarray(a, float) for a in (instants, values, target))
    if not inst.size:
        return np.full(target.size, np.nan)
    idx = np.searchsorted(inst, target, "right") - 1
    j = np.clip(idx, 0, inst.size - 1)
    return np.where((idx >= 0) & (target - inst[j] <= max_age), v[j], np.nan)


def hold_to_clock(grid: Grid, values, target: np.ndarray, max_age: float) -> np.ndarray:
    """A state signal (a flag, an enum) on the target clock: the latest sample at or before each
    target instant, NaN where it is older than max_age s."""
    return latest_at(grid.instants, values, target, max_age)
