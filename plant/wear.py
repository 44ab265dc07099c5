"""The drivetrain over a vehicle's life: ageing and sudden changes of the damper, per start.

Pure numerics (and the parsing of the command-line specs); the plant applies it at each start
(plant.simulate).  The start index n counts a vehicle's starts from 0 (its first start ever);
a run that continues a vehicle's life starts at n = first_start.  Each worn parameter p has
the factor

    f_p(n) = (1 + r_p·n/1000) · Π_{steps s of p with k_s ≤ n} (1 + s) · g_p(n)

with r_p the linear wear per 1000 starts (--wear p=-8%/1000starts), the steps (--step
p=-30%@k) and g_p the schedule (--wear-schedule: factors at given start indices, linearly
interpolated, held beyond its ends).  Parameters (WEAR_PARAMETERS): ``keq`` scales the
reduced stiffness Keq of eq. (6) exactly, by solving the damper stiffness (both stages by one
factor) with the other shafts fixed: 1/K23' = 1/(f·Keq) − (1/Keq − 1/K23); ``K23`` scales both
damper stages, ``K23_stage1``/``K23_stage2`` one, ``C23`` the damper's damping.
"""
from __future__ import annotations

import csv
import io
import json
import math
import re
from dataclasses import asdict, dataclass, replace

import numpy as np

from .model import drivetrain_mode, reduce_to_2dof
from .params import Drivetrain, ParamsError, params_from_dict

WEAR_PARAMETERS = {
    "keq": "the reduced stiffness Keq of eq. (6), through both damper stages",
    "K23": "both damper stages' stiffness",
    "K23_stage1": "the damper's first-stage stiffness",
    "K23_stage2": "the damper's second-stage stiffness",
    "C23": "the damper's viscous damping",
}
MAX_SCHEDULE_ROWS = 100_000
_RATE = re.compile(r"^(\w+)=([+-]?\d+(?:\.\d*)?(?:[eE][+-]?\d+)?)%/(\d+(?:\.\d*)?(?:[eE][+-]?\d+)?)\s*starts?$")
_STEP = re.compile(r"^(\w+)=([+-]?\d+(?:\.\d*)?(?:[eE][+-]?\d+)?)%@(\d+)$")


@dataclass(frozen=True)
class Wear:
    """Linear wear rates (fraction per 1000 starts), steps (name, fraction, start index k) and a
    schedule (name, start indices, factors) of the worn parameters; first_start: the start
    index of this run's first start."""

    rates_per_1000_starts: tuple = ()     # ((name, fraction), ...)
    steps: tuple = ()                     # ((name, fraction, k), ...)
    schedule: tuple = ()                  # ((name, (n, ...), (factor, ...)), ...)
    first_start: int = 0

    @property
    def changes(self) -> bool:
        return bool(self.rates_per_1000_starts or self.steps or self.schedule)

    def names(self) -> list[str]:
        seen = [r[0] for r in self.rates_per_1000_starts] + [s[0] for s in self.steps] + [s[0] for s in self.schedule]
        return sorted(set(seen))

    def factors(self, n: int) -> dict[str, float]:
        """{parameter: f_p(n)} for every worn parameter (module doc)."""
        out = dict.fromkeys(self.names(), 1.0)
        for name, rate in self.rates_per_1000_starts:
            out[name] *= 1.0 + rate * n / 1000.0
        for name, size, k in self.steps:
            if n >= k:
                out[name] *= 1.0 + size
        for name, at, factor in self.schedule:
            out[name] *= float(np.interp(n, at, factor))
        return out

    def breakpoints(self, first: int, last: int) -> list[int]:
        """The start indices in [first, last] where a factor can take its extreme values
        (each factor is piecewise linear in n): the ends, each side of a step, schedule points."""
        points = {first, last}
        for _, _, k in self.steps:
            points |= {k - 1, k}
        for _, at, _ in self.schedule:
            points |= {int(a) for a in at} | {int(math.ceil(a)) for a in at}
        return sorted(p for p in points if first <= p <= last)

    def drivetrain(self, dt: Drivetrain, n: int) -> Drivetrain:
        """The drivetrain at start index n; ParamsError when a parameter leaves its physical
        range (plant.params.RANGES) or a factor is not positive."""
        factors = self.factors(n)
        for name, f in factors.items():
            if not (math.isfinite(f) and f > 0.0):
                raise ParamsError(f"wear: at start {n} the factor of {name} is {f:.4g} (must stay > 0)")
        changes = {}
        for name in ("K23_stage1", "K23_stage2", "C23"):
            changes[name] = getattr(dt, name) * factors.get(name, 1.0) * (
                factors.get("K23", 1.0) if name != "C23" else 1.0)
        worn = replace(dt, **changes)
        if "keq" in factors:
            keq = reduce_to_2dof(worn).keq
            rest = 1.0 / keq - 1.0 / worn.K23_stage2        # the chain's compliance without the damper
            inv = 1.0 / (factors["keq"] * keq) - rest
            if not inv > 0.0:
                raise ParamsError(f"wear: at start {n} Keq × {factors['keq']:.4g} = {factors['keq'] * keq:.6g} "
                                  f"N·m/rad is stiffer than the shafts without the damper allow "
                                  f"({1.0 / rest:.6g})")
            g = 1.0 / inv / worn.K23_stage2
            worn = replace(worn, K23_stage1=worn.K23_stage1 * g, K23_stage2=worn.K23_stage2 * g)
        try:
            params_from_dict({"drivetrain": asdict(worn)}, source=f"wear at start {n}")
        except ParamsError as exc:
            raise ParamsError(f"{exc} ({self.describe()})") from None
        return worn

    def check(self, dt: Drivetrain, starts: int) -> None:
        """ParamsError unless every start of a run of `starts` starts has a valid drivetrain."""
        for n in self.breakpoints(self.first_start, self.first_start + starts - 1):
            self.drivetrain(dt, n)

    def describe(self) -> str:
        parts = [f"{n}={100 * r:+g}%/1000starts" for n, r in self.rates_per_1000_starts]
        parts += [f"{n}={100 * s:+g}%@{k}" for n, s, k in self.steps]
        parts += [f"{n} schedule of {len(at)} points" for n, at, _ in self.schedule]
        return ", ".join(parts) or "no wear"

    def to_dict(self) -> dict:
        return {"first_start": self.first_start,
                "rates_per_1000_starts": dict(self.rates_per_1000_starts),
                "steps": [{"parameter": n, "fraction": s, "at": k} for n, s, k in self.steps],
                "schedule": {n: {"start": list(at), "factor": list(f)} for n, at, f in self.schedule}}


def start_truth(dt: Drivetrain) -> dict:
    """What the ECU estimates, true for this drivetrain: Keq and the inertias of eq. (6), its
    natural frequency (eq. 6), the 6-DOF damper mode (ω_n, ζ, ω_d) and the damper parameters."""
    red = reduce_to_2dof(dt)
    mode = drivetrain_mode(dt)
    return {"keq": red.keq, "keq_stage1": reduce_to_2dof(dt, 1).keq, "inertia_isg": red.inertia_isg,
            "inertia_ice": red.inertia_ice, "natural_frequency_hz": red.natural_frequency_hz,
            "mode_natural_frequency_hz": mode.natural_frequency_hz,
            "mode_damped_frequency_hz": mode.damped_frequency_hz, "damping_ratio": mode.damping_ratio,
            "K23_stage1": dt.K23_stage1, "K23_stage2": dt.K23_stage2, "C23": dt.C23}


def _name(name: str, spec: str, option: str) -> str:
    if name not in WEAR_PARAMETERS:
        raise ParamsError(f"{option} {spec}: unknown parameter {name!r}; one of {', '.join(WEAR_PARAMETERS)}")
    return name


def parse_rate(spec: str) -> tuple[str, float]:
    """'keq=-8%/1000starts' → ('keq', −0.08): the fraction per 1000 starts."""
    m = _RATE.match(spec.strip())
    if not m:
        raise ParamsError(f"--wear {spec}: expected NAME=±P%/Nstarts, e.g. keq=-8%/1000starts")
    per = float(m.group(3))
    rate = float(m.group(2)) / 100.0 * 1000.0 / per if per > 0 else math.inf
    if not (math.isfinite(rate) and abs(rate) <= 1e6):
        raise ParamsError(f"--wear {spec}: the rate must be finite, at most 1e6 per 1000 starts, over a positive number of starts")
    return _name(m.group(1), spec, "--wear"), rate


def parse_step(spec: str) -> tuple[str, float, int]:
    """'keq=-30%@120' → ('keq', −0.3, 120): the fraction, from start index 120 on."""
    m = _STEP.match(spec.strip())
    if not m:
        raise ParamsError(f"--step {spec}: expected NAME=±P%@K, e.g. keq=-30%@120 (K: a start index)")
    size = float(m.group(2)) / 100.0
    if not (math.isfinite(size) and size > -1.0):
        raise ParamsError(f"--step {spec}: the change must be more than -100 %")
    return _name(m.group(1), spec, "--step"), size, int(m.group(3))


def parse_schedule(text: str, source: str) -> tuple:
    """A schedule from CSV (header ``start,NAME[,NAME…]``, one row per start index) or JSON
    (``{"start": [...], "NAME": [...]}`` or a list of ``{"start": n, "NAME": f}`` rows): factors
    at start indices, strictly increasing, factors finite and > 0."""
    stripped = text.lstrip()
    try:
        if stripped.startswith(("{", "[")):
            data = json.loads(text)
            if isinstance(data, list):
                if not all(isinstance(r, dict) for r in data):
                    raise ParamsError(f"{source}: a JSON schedule is a list of objects or an object of lists")
                keys = sorted({k for r in data for k in r})
                data = {k: [r.get(k) for r in data] for k in keys}
        else:
            rows = list(csv.reader(io.StringIO(text)))
            if len(rows) < 2:
                raise ParamsError(f"{source}: a CSV schedule needs a header (start,NAME…) and rows")
            header = [h.strip() for h in rows[0]]
            body = [r for r in rows[1:] if any(c.strip() for c in r)]
            if any(len(r) != len(header) for r in body):
                raise ParamsError(f"{source}: every row needs {len(header)} columns")
            data = {h: [float(r[i]) for r in body] for i, h in enumerate(header)}
    except json.JSONDecodeError as exc:
        raise ParamsError(f"{source}: not valid JSON: {exc}") from None
    except ValueError as exc:
        raise ParamsError(f"{source}: not a number: {exc}") from None
    if not isinstance(data, dict) or "start" not in data or len(data) < 2:
        raise ParamsError(f"{source}: a schedule needs a 'start' column and at least one parameter")
    columns = {}
    for key, values in data.items():
        if not isinstance(values, list) or not values or len(values) > MAX_SCHEDULE_ROWS or \
                any(isinstance(v, bool) or not isinstance(v, (int, float)) for v in values):
            raise ParamsError(f"{source}: {key}: expected 1…{MAX_SCHEDULE_ROWS} numbers")
        columns[key] = np.asarray(values, dtype=float)
    at = columns.pop("start")
    if any(len(v) != len(at) for v in columns.values()):
        raise ParamsError(f"{source}: every column needs as many values as 'start'")
    if not (np.all(np.isfinite(at)) and np.all(at >= 0) and np.all(np.diff(at) > 0)):
        raise ParamsError(f"{source}: start indices must be ≥ 0 and strictly increasing")
    out = []
    for name, factor in columns.items():
        _name(name, source, "--wear-schedule")
        if not (np.all(np.isfinite(factor)) and np.all(factor > 0)):
            raise ParamsError(f"{source}: {name}: factors must be finite and > 0")
        out.append((name, tuple(at.tolist()), tuple(factor.tolist())))
    return tuple(out)
