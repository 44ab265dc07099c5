"""Quarantine of learned sets that jump beyond physics (issue 17, point 1).

The learning's own checks (ecu.learning.LearningBounds: ranges, σ, conditioning) judge one start
alone.  A sender that falsifies a speed consistently (a masquerader with valid CRCs, engine
speed ×1.02) passes them: its starts are self-consistent, only not this drivetrain's.  Two
things a start cannot change are checked here:

* the gear ratio is a design datum (tooth counts): a learned i more than `gear_ratio_tolerance`
  off the nominal model's is not this gearbox.  0.3 %: the learning's own i error is 0.002 % on
  our plant (α/β), 0.14 % at most on the foreign simulator's 28 starts (i from the speeds);
* a start-to-start change: each learned value against the median of the last accepted sets,
  in units of their scatter (1.4826 × MAD, at least `min_relative_scatter` of the median) and
  of the start's own σ combined; beyond `max_jump_sigmas` it is a different drivetrain (or a
  different sender), not the next start of this one.  Checked once `min_history` sets are there.
  A drivetrain that really changed (a new damper) is learned once `confirm_starts` consecutive
  quarantined starts agree among themselves: that level then replaces the history.

Pure functions; the pipeline keeps the history (ecu.pipeline) and the store the rejected
results apart from the learned set (ecu.store: history entries with params_accepted false).
"""
from __future__ import annotations

import math
import statistics
from dataclasses import dataclass

JUMP_PARAMS = ("keq", "gear_ratio", "inertia_isg", "inertia_ice")


@dataclass(frozen=True)
class Plausibility:
    # relative; None: i is learned like the others (the paper's "all four 20 % off" experiment)
    gear_ratio_tolerance: float | None = 0.003
    max_jump_sigmas: float = 8.0     # "many σ": honest starts' values are within ~4σ of their median
    min_history: int = 5             # accepted sets before the start-to-start check applies
    history: int = 50                # accepted sets it looks back on
    # scatter floor: our plant's noisy starts scatter 1.8 % (Keq) to 3 % (J_ICE) 1σ, clean ones
    # 0.1-0.5 %; without a floor a clean history would call a 1 % change 10σ
    min_relative_scatter: float = 0.01
    # consecutive quarantined jumps that agree among themselves (each within max_jump_sigmas of
    # the others' median, the scatter floor as the scatter) confirm a new level: it is learned
    confirm_starts: int = 3


def gear_ratio_reason(learned_ratio: float, nominal_ratio: float | None, config: Plausibility) -> str | None:
    """Why a learned gear ratio is not this gearbox's, or None."""
    tol = config.gear_ratio_tolerance
    if tol is None or nominal_ratio is None or not math.isfinite(learned_ratio):
        return None
    off = learned_ratio / nominal_ratio - 1.0
    if abs(off) > tol:
        return (f"gear ratio {learned_ratio:.4f} is {100 * off:+.2f} % off the design value "
                f"{nominal_ratio:.4f} (allowed ±{100 * tol:g} %): implausible, quarantined")
    return None


def confirmed_level(jumped: list[dict], config: Plausibility) -> bool:
    """True where the last `confirm_starts` quarantined jumps agree among themselves."""
    last = jumped[-config.confirm_starts:]
    if config.confirm_starts < 2 or len(last) < config.confirm_starts:
        return False
    among = Plausibility(max_jump_sigmas=config.max_jump_sigmas, min_history=len(last) - 1,
                         history=len(last), min_relative_scatter=config.min_relative_scatter)
    return all(jump_reason(s, {}, last[:k] + last[k + 1:], among) is None for k, s in enumerate(last))


def jump_reason(values: dict, std: dict, history: list[dict], config: Plausibility) -> str | None:
    """Why a learned set is a jump beyond the history's scatter, or None.  `history`: the
    earlier accepted sets (dicts of JUMP_PARAMS), oldest first."""
    recent = history[-config.history:]
    if len(recent) < config.min_history:
        return None
    worst = None
    for name in JUMP_PARAMS:
        x = values.get(name)
        past = [h[name] for h in recent if isinstance(h.get(name), (int, float)) and math.isfinite(h[name])]
        if x is None or not math.isfinite(x) or len(past) < config.min_history:
            continue
        med = statistics.median(past)
        mad = 1.4826 * statistics.median(abs(p - med) for p in past)
        scatter = max(mad, config.min_relative_scatter * abs(med))
        own = std.get(name, 0.0)
        own = own if isinstance(own, (int, float)) and math.isfinite(own) else 0.0
        z = abs(x - med) / math.hypot(scatter, own)
        if z > config.max_jump_sigmas and (worst is None or z > worst[0]):
            worst = (z, name, x, med, scatter)
    if worst is None:
        return None
    z, name, x, med, scatter = worst
    return (f"{name} {x:.4g} jumped {100 * (x / med - 1):+.1f} % from the last {len(recent)} starts' "
            f"median {med:.4g} ({z:.0f}σ, scatter {100 * scatter / abs(med):.1f} %): implausible, quarantined")
