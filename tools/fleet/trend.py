"""The damper's trend over each vehicle's life, from the fleet table's rows (issue 18, point 2).

Pure numeric core (``analyse`` and the tests it is made of); the files in ``write_report``.

Per vehicle, its rows in order (logs by name, then t_start): the start counter n is the row's
position, so a rejected start (params_accepted false, or a failed log's row) keeps its place
but is skipped (and counted).  For each quantity y of QUANTITIES over n:

* slope: Theil–Sen (median of the pairwise slopes), σ from Sen's rank confidence interval at
  68.27 % (half its width), both per 1000 starts.  A stepped vehicle's slope is Theil–Sen
  within each segment, the two weighted by 1/σ² (``step_fit``).
* start-to-start noise: σ_r, the standard deviation of the residuals r about the fit, and ρ
  their lag-1 correlation: successive starts are correlated (the ECU carries its learned model
  from one start to the next; fleet medians 0-0.16 on our plant), and means or slopes over many
  starts vary by κ = √((1 + ρ)/(1 − ρ)) more than for independent ones (AR(1)).  κ multiplies
  Sen's σ; σ_noise = κ·σ_r is the long-run σ the tests use.  ρ is bias-corrected (Kendall:
  +(1 + 3ρ)/n), clipped to 0…0.9 and at least the fleet's median ρ of that quantity
  (``fleet_correlation``): one vehicle's 40 starts know their ρ only to ±0.17, and an
  underestimated ρ is a false alarm.  Standard deviations, not MADs: the resonance estimate is
  bimodal (the CWT ridge at 13.0 or 14.4 Hz), where a MAD understates how a mean varies.
  The measured start-to-start σ from successive differences, SD(Δy)/√2, is reported too.
* drift: Δ = mean(last M) − mean(first N); flagged when |Δ| > t·σ_noise·√(1/N + 1/M), t the
  two-sided Student quantile (ν = n − 2) at the per-test false-alarm rate.
* step (change point, ``step_test``): the max over splits k of the t statistic of c in
  y = a + b·x + c·[n ≥ k] (a likelihood-ratio scan), its σ corrected for the correlation as
  above, against the Student quantile with a Bonferroni bound over the splits.  The line term
  takes up a linear drift, so a drift is not a step; the step's size c is then refitted
  (medians of the detrended segments, ``step_fit``).

False alarms: 4 quantities × 2 tests per vehicle share the per-vehicle rate α (Bonferroni:
α/8 each), so a vehicle without change is flagged with probability ≤ α, a fleet of V vehicles
has at least one false flag with probability ≤ V·α (both stated in the result).  Measured on
300 simulated vehicles of AR(1) noise (ρ 0, 0.15, 0.3; 36, 60, 200 starts) at α = 0.05: 2.3-4.3 %
of them flagged.

Slopes against the truth (tools.fleet.generate, 3 fleets of 20 vehicles × 60 starts, seeds 0-2:
15 ageing, 3 stepped, 42 unchanged; 0 false flags): z = (slope − truth)/σ within ±2 for the
natural frequency 59/60, Keq 57/60, damping ratio 57/60 (rms z 0.94, 1.11, 0.90) and the
resonance 60/60 (rms 0.53) against its truth, the trend of the CWT peak of the plant's true
torque (generate.table_truth_slopes), which shares the estimate's start-to-start scatter.  The
resonance's σ holds for its bimodal scatter: on the 42 unchanged vehicles (true slope 0) its z
has rms 0.99, 41/42 within ±2.  Against the damper mode's frequency the resonance is within 2σ
for only 8 of the 15 ageing vehicles (max 4.6σ), the true torque's CWT peak for 10 (max 6.1σ):
the peak lies above or below the mode by the crank angle the start begins at, in shares that
move with the wear.  A log's first start begins at a fixed angle and peaks ~0.7 Hz higher (the
true torque's too), which tilts the resonance of a life of 3 logs by about −1 per 1000 starts
(mean z −0.40 on the unchanged vehicles).
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

QUANTITIES = ("natural_frequency_hz", "resonance_frequency_hz", "keq", "damping_ratio")
UNITS = {"natural_frequency_hz": "Hz", "resonance_frequency_hz": "Hz", "keq": "N·m/rad", "damping_ratio": ""}
SIGMA_CONFIDENCE = 0.6827       # Sen's interval at ±1 σ
TESTS_PER_QUANTITY = 2          # drift and step
MAX_PAIRWISE_POINTS = 2000      # Theil–Sen's pairs: 2 M (≈ 0.3 s); longer lives on block means
MAX_SPLITS = 1000               # the step scan's splits: beyond, every s-th, then ±s around the best
STEP_CHUNK = 256                # splits of the step scan per block of work (memory n × 256 floats)


@dataclass(frozen=True)
class TrendConfig:
    """false_alarm_rate: per vehicle, all its tests together; baseline_starts/recent_starts: N
    and M of the drift test (each at most a quarter of the vehicle's starts); min_starts: fewer
    accepted starts are not tested; min_segment: the shortest segment of a step."""

    false_alarm_rate: float = 1e-3
    baseline_starts: int = 50
    recent_starts: int = 50
    min_starts: int = 12
    min_segment: int = 4

    def per_test_rate(self) -> float:
        return self.false_alarm_rate / (len(QUANTITIES) * TESTS_PER_QUANTITY)


def theil_sen(x, y) -> tuple[float, float, float]:
    """(slope, σ of the slope, intercept) of y on x: Theil–Sen, σ from Sen's 68.27 % interval.
    Beyond MAX_PAIRWISE_POINTS points (n²/2 pairs) on the means of consecutive blocks."""
    from scipy.stats import theilslopes
    x, y = np.asarray(x, float), np.asarray(y, float)
    if x.size > MAX_PAIRWISE_POINTS:
        blocks = np.array_split(np.arange(x.size), MAX_PAIRWISE_POINTS)
        x = np.array([x[b].mean() for b in blocks])
        y = np.array([y[b].mean() for b in blocks])
    res = theilslopes(y, x, alpha=SIGMA_CONFIDENCE)
    return float(res[0]), float(res[3] - res[2]) / 2.0, float(res[1])


def noise_sigma(y) -> float:
    """The measured start-to-start noise σ from successive differences: SD(Δy)/√2."""
    d = np.diff(np.asarray(y, float))
    return float(np.std(d, ddof=1) / math.sqrt(2.0)) if d.size >= 2 else math.nan


def correlation_factor(r, rho_floor: float = 0.0) -> tuple[float, float, float]:
    """(σ_r, ρ, κ) of residuals r: their standard deviation, lag-1 correlation (clipped to
    0…0.9) and κ = √((1 + ρ)/(1 − ρ)), the factor by which a mean's or slope's σ over many
    correlated (AR(1)) starts exceeds that of independent ones."""
    r = np.asarray(r, float)
    e = r - r.mean()
    ss = float(e @ e)
    if r.size < 3 or ss <= 0.0:
        return 0.0, rho_floor, math.sqrt((1.0 + rho_floor) / (1.0 - rho_floor))
    r1 = float(e[:-1] @ e[1:]) / ss
    rho = min(0.9, max(rho_floor, r1 + (1.0 + 3.0 * r1) / r.size))      # Kendall's small-sample bias
    return math.sqrt(ss / (r.size - 1)), rho, math.sqrt((1.0 + rho) / (1.0 - rho))


def drift_threshold(sigma: float, n_base: int, n_recent: int, n_total: int, rate: float) -> float:
    """t·σ·√(1/N + 1/M): |mean(last M) − mean(first N)| beyond it has probability `rate` without
    change, for noise of long-run σ (t: two-sided Student quantile, ν = n − 2)."""
    from scipy.stats import t as student
    return float(student.ppf(1.0 - rate / 2.0, max(1, n_total - 2)) * sigma * math.sqrt(1.0 / n_base + 1.0 / n_recent))


def drift_test(y, sigma: float, n_base: int, n_recent: int, rate: float) -> dict:
    """The change since the first N starts: Δ = mean(last M) − mean(first N), and its threshold."""
    y = np.asarray(y, float)
    base = float(np.mean(y[:n_base]))
    change = float(np.mean(y[-n_recent:]) - base)
    threshold = drift_threshold(sigma, n_base, n_recent, y.size, rate)
    return {"change": change, "threshold": threshold, "baseline": base, "n_base": int(n_base),
            "n_recent": int(n_recent), "flagged": bool(abs(change) > threshold)}


def _scan_splits(q, y_r, ks, rho_floor: float = 0.0) -> tuple[float, int]:
    """(max |t_k|, its k) over the splits ks; q: orthonormal basis of [1, x], y_r: y's residual on it."""
    n = y_r.size
    best_t, best_k = 0.0, int(ks[0])
    index = np.arange(n)[:, None]
    for chunk in np.array_split(ks, max(1, ks.size // STEP_CHUNK + 1)):
        s_r = (index >= chunk[None, :]).astype(float)
        s_r -= q @ (q.T @ s_r)
        norm2 = np.einsum("ij,ij->j", s_r, s_r)
        c = (s_r.T @ y_r) / norm2
        e = y_r[:, None] - s_r * c
        rss = np.einsum("ij,ij->j", e, e)
        lag1 = np.einsum("ij,ij->j", e[:-1], e[1:])
        r1 = np.divide(lag1, rss, out=np.zeros_like(rss), where=rss > 0)
        rho = np.clip(r1 + (1.0 + 3.0 * r1) / n, rho_floor, 0.9)     # Kendall's small-sample bias
        se = np.sqrt((1.0 + rho) / (1.0 - rho)) * np.sqrt(rss / max(1, n - 3) / norm2)
        t = np.divide(np.abs(c), se, out=np.full_like(c, np.inf), where=se > 0)
        j = int(np.argmax(t))
        if t[j] > best_t:
            best_t, best_k = float(t[j]), int(chunk[j])
    return best_t, best_k


def step_test(x, y, rate: float, min_segment: int = 4, rho_floor: float = 0.0) -> dict:
    """Change point: for each split k (min_segment ≤ k ≤ n − min_segment) the least-squares fit
    y = a + b·x + c·[index ≥ k] and the t statistic of c, t_k = ĉ/(κ_k·σ_k·√((AᵀA)⁻¹)_cc) with
    σ_k = √(RSS/(n − 3)) and κ_k the correlation factor of that fit's residuals; the step is at
    the k of max |t_k|, flagged when it passes the Student quantile (ν = n − 3) at rate/(2·K) for K splits
    (Bonferroni over the splits: a false alarm ≤ rate).  The line term takes up a drift.  Past
    MAX_SPLITS splits, every s-th is scanned, then ±s around the best (all of them counted)."""
    from scipy.stats import t as student
    x, y = np.asarray(x, float), np.asarray(y, float)
    n = y.size
    ks = np.arange(min_segment, n - min_segment + 1)
    if ks.size == 0:
        return {"index": 0, "at": None, "statistic": 0.0, "threshold": math.inf, "flagged": False}
    # partial regression: with ỹ and s̃_k the residuals of y and [index ≥ k] on [1, x],
    # ĉ_k = s̃_k·ỹ/‖s̃_k‖², var ĉ_k = σ²/‖s̃_k‖², e_k = ỹ − ĉ_k·s̃_k (splits in chunks: O(n·chunk) memory)
    q, _ = np.linalg.qr(np.column_stack((np.ones(n), x - x.mean())))
    y_r = y - q @ (q.T @ y)
    stride = max(1, -(-ks.size // MAX_SPLITS))
    coarse = ks[::stride]
    best_t, best_k = _scan_splits(q, y_r, coarse, rho_floor)
    tested = coarse.size
    if stride > 1:                  # refine around the best coarse split at full resolution
        fine = ks[(ks > best_k - stride) & (ks < best_k + stride)]
        t_fine, k_fine = _scan_splits(q, y_r, fine, rho_floor)
        tested += fine.size
        if t_fine > best_t:
            best_t, best_k = t_fine, k_fine
    threshold = float(student.ppf(1.0 - rate / (2.0 * tested), max(1, n - 3)))
    return {"index": best_k, "at": float(x[best_k]), "statistic": best_t, "threshold": threshold,
            "flagged": bool(best_t > threshold)}


def step_fit(x, y, k: int, rho_floor: float = 0.0) -> tuple[float, float, float, float]:
    """(slope, σ, intercept, step c) of y = a + b·x + c·[index ≥ k]: b from Theil–Sen within each
    segment (pairs across the step would carry it), the two weighted by 1/σ², σ = (Σ 1/σᵢ²)^-½
    times κ of the residuals; c and a from the medians of the detrended segments."""
    x, y = np.asarray(x, float), np.asarray(y, float)
    after = np.arange(y.size) >= k
    fits = [theil_sen(x[m], y[m]) for m in (~after, after) if m.sum() >= 3]
    weights = [1.0 / f[1] ** 2 if f[1] > 0 else 0.0 for f in fits]
    if not fits or sum(weights) == 0.0:
        return math.nan, math.nan, math.nan, math.nan
    b = sum(w * f[0] for w, f in zip(weights, fits)) / sum(weights)
    sigma = 1.0 / math.sqrt(sum(weights))
    detrended = y - b * x
    a = float(np.median(detrended[~after]))
    c = float(np.median(detrended[after]) - a)
    kappa = correlation_factor(detrended - a - c * after, rho_floor)[2]
    return b, kappa * sigma, a, c


def quantity_trend(x, y, config: TrendConfig, rho_floor: float = 0.0) -> dict:
    """Slope, noise, drift test and change-point test of one quantity y over the start index x."""
    x, y = np.asarray(x, float), np.asarray(y, float)
    rate = config.per_test_rate()
    n = y.size
    slope, sigma, intercept = theil_sen(x, y)
    sigma_r, rho, kappa = correlation_factor(y - (intercept + slope * x), rho_floor)
    sigma *= kappa
    noise = kappa * sigma_r
    window = max(2, min(n // 4, config.baseline_starts))
    drift = drift_test(y, noise, window, max(2, min(n // 4, config.recent_starts)), rate)
    out = {"per_1000_starts": 1e3 * slope, "sigma": 1e3 * sigma, "intercept": intercept,
           "noise_sigma": noise, "start_to_start_sigma": noise_sigma(y), "lag1_correlation": rho, "n": int(n), "drift": drift,
           "step": step_test(x, y, rate, config.min_segment, rho_floor)}
    if drift["baseline"]:
        out["relative_per_1000_starts"] = 1e3 * slope / drift["baseline"]
    return out


def _finite(v) -> bool:
    return isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, (bool, np.bool_)) \
        and math.isfinite(v)


def _has_error(row: dict) -> bool:
    """The row's error is a non-empty string (None, NaN from a table reader: no error)."""
    e = row.get("error")
    return isinstance(e, str) and bool(e.strip())


def _accepted(row: dict) -> bool:
    """params_accepted as a bool, also as a table reader gives it back (numpy bool, 1, "true")."""
    a = row.get("params_accepted")
    if isinstance(a, str):
        return a.strip().lower() in ("true", "1")
    return bool(a) if a is not None and not (isinstance(a, float) and math.isnan(a)) else False


def _natural(text: str) -> tuple:
    """'day10.log' after 'day9.log': digit runs compare as numbers."""
    import re
    return tuple(int(part) if part.isdigit() else part for part in re.split(r"(\d+)", text))


def vehicle_series(rows: list[dict]) -> tuple[dict, int, int, int]:
    """The vehicle's rows in start order → ({quantity: (n, y)}, starts, skipped, failed logs): n
    is the row's position (the start counter); rows with an error or params_accepted false are
    skipped, a failed log's row (an error and no t_start) is no start and counted apart."""
    ordered = sorted(rows, key=lambda r: (_natural(str(r.get("source", ""))),
                                          r["t_start"] if _finite(r.get("t_start")) else math.inf))
    failed = sum(1 for r in ordered if _has_error(r) and not _finite(r.get("t_start")))
    ordered = [r for r in ordered if not (_has_error(r) and not _finite(r.get("t_start")))]
    series = {q: ([], []) for q in QUANTITIES}
    skipped = 0
    for n, r in enumerate(ordered):
        if _has_error(r) or not _accepted(r):
            skipped += 1
            continue
        for q in QUANTITIES:
            if _finite(r.get(q)):
                series[q][0].append(n)
                series[q][1].append(float(r[q]))
    return ({q: (np.array(a, float), np.array(b, float)) for q, (a, b) in series.items()}, len(ordered), skipped,
            failed)


def _fmt(v: float) -> str:
    return f"{v:.4g}"


def vehicle_trend(rows: list[dict], config: TrendConfig = TrendConfig(), rho_floor: dict | None = None) -> dict:
    """One vehicle's entry of ``analyse``; rho_floor: {quantity: the fleet's start-to-start
    correlation}, the least ρ its tests assume (fleet_correlation)."""
    rho_floor = rho_floor or {}
    series, n_starts, skipped, failed = vehicle_series(rows)
    rate = config.per_test_rate()
    out = {"flag": None, "slopes": {}, "n_starts": n_starts, "n_skipped": skipped, "n_failed_logs": failed,
           "reasons": [], "step_window": None,
           "step_at": None, "tests": {}}
    tested = {q: s for q, s in series.items() if s[1].size >= config.min_starts}
    if not tested:
        out["reasons"].append(f"not tested: fewer than {config.min_starts} accepted starts")
        return out
    trends = {q: quantity_trend(x, y, config, rho_floor.get(q, 0.0)) for q, (x, y) in tested.items()}
    steps = [q for q, t in trends.items() if t["step"]["flagged"]]
    if steps:
        q0 = max(steps, key=lambda q: trends[q]["step"]["statistic"] / trends[q]["step"]["threshold"])
        k = trends[q0]["step"]["index"]
        at = trends[q0]["step"]["at"]
        out["flag"], out["step_at"] = "step", int(at)
        # the step happened after the last accepted start before it (rejected starts between:
        # the ECU quarantines a learned value that jumps, ecu.plausibility)
        x0 = tested[q0][0]
        out["step_window"] = [int(x0[k - 1]) + 1 if k > 0 else 0, int(at)]
        for q in steps:
            t = trends[q]
            out["reasons"].append(f"{q}: a step at start {int(t['step']['at'])} (after start "
                                  f"{out['step_window'][0] - 1}), |t| = {t['step']['statistic']:.3g} "
                                  f"> {t['step']['threshold']:.3g} (false-alarm rate {rate:.2g} per test)")
        for q, (x, y) in tested.items():      # refit: one step at the common index k, then the slope
            kq = int(np.searchsorted(x, at))
            if config.min_segment <= kq <= y.size - config.min_segment:
                b, sigma, a, c = step_fit(x, y, kq, rho_floor.get(q, 0.0))
                trends[q].update({"per_1000_starts": 1e3 * b, "sigma": 1e3 * sigma, "intercept": a,
                                  "slope_model": "line+step"})
                trends[q]["step"]["size"] = c
                base = trends[q]["drift"]["baseline"]
                if base:
                    trends[q]["relative_per_1000_starts"] = 1e3 * b / base
                    trends[q]["step"]["relative_size"] = c / base
        for q in steps:
            if "size" in trends[q]["step"]:
                size = trends[q]["step"]["size"]
                rel = trends[q]["step"].get("relative_size")
                out["reasons"].append(f"{q}: step size {_fmt(size)} {UNITS[q]}"
                                      + (f" ({100 * rel:+.1f} %)" if rel is not None else ""))
    else:
        drifts = [q for q, t in trends.items() if t["drift"]["flagged"]]
        if drifts:
            out["flag"] = "drift"
        for q in drifts:
            d = trends[q]["drift"]
            rel = d["change"] / d["baseline"] if d["baseline"] else math.nan
            out["reasons"].append(
                f"{q}: {_fmt(d['change'])} {UNITS[q]} ({100 * rel:+.1f} %), the last {d['n_recent']} starts' mean "
                f"against the first {d['n_base']} starts', beyond "
                f"±{_fmt(d['threshold'])} (false-alarm rate {rate:.2g} per test); slope "
                f"{_fmt(trends[q]['per_1000_starts'])} ± {_fmt(trends[q]['sigma'])} per 1000 starts")
    out["slopes"] = {q: {k: t[k] for k in ("per_1000_starts", "sigma", "relative_per_1000_starts") if k in t}
                     for q, t in trends.items()}
    out["tests"] = trends
    for q in set(QUANTITIES) - set(tested):
        out["reasons"].append(f"{q}: not tested ({series[q][1].size} accepted values)")
    return out


def fleet_correlation(by_vehicle: dict, config: TrendConfig) -> dict:
    """{quantity: ρ}: the median over the vehicles (with ≥ min_starts accepted values) of the
    bias-corrected lag-1 correlation of their residuals about their Theil–Sen line.  The
    correlation comes from the ECU (one pipeline for all vehicles), and one vehicle's 40 starts
    tell it only to ±0.17; the median over a fleet is robust to the few with a step."""
    values = {q: [] for q in QUANTITIES}
    for rows in by_vehicle.values():
        for q, (x, y) in vehicle_series(rows)[0].items():
            if y.size >= config.min_starts:
                b, _, a = theil_sen(x, y)
                values[q].append(correlation_factor(y - a - b * x)[1])
    return {q: float(np.median(v)) if v else 0.0 for q, v in values.items()}


def analyse(rows, config: TrendConfig = TrendConfig()) -> dict:
    """{"vehicles": {id: {flag, slopes, n_starts, n_skipped, reasons, step_at, tests}},
    "false_alarm_rate": {per_vehicle, per_test, fleet_bound}, "config", "counts"} from the
    fleet table's rows (dicts with vehicle, source, t_start, params_accepted, error and the
    QUANTITIES)."""
    if not 0.0 < config.false_alarm_rate < 1.0:
        raise ValueError("false_alarm_rate must be in (0, 1)")
    by_vehicle: dict[str, list] = {}
    for r in rows:
        by_vehicle.setdefault(str(r.get("vehicle")), []).append(r)
    rho = fleet_correlation(by_vehicle, config)
    vehicles = {v: vehicle_trend(by_vehicle[v], config, rho) for v in sorted(by_vehicle)}
    flags = [e["flag"] for e in vehicles.values()]
    return {"vehicles": vehicles, "quantities": list(QUANTITIES),
            "false_alarm_rate": {"per_vehicle": config.false_alarm_rate, "per_test": config.per_test_rate(),
                                 "fleet_bound": min(1.0, len(vehicles) * config.false_alarm_rate)},
            "config": asdict(config), "fleet_lag1_correlation": rho,
            "counts": {"vehicles": len(vehicles), "drift": flags.count("drift"), "step": flags.count("step"),
                       "rows": sum(e["n_starts"] for e in vehicles.values()),
                       "skipped": sum(e["n_skipped"] for e in vehicles.values()),
                       "failed_logs": sum(e["n_failed_logs"] for e in vehicles.values())}}


# ---------------------------------------------------------------- the files (I/O edge)

LABELS = {"natural_frequency_hz": "natural frequency (Hz)", "resonance_frequency_hz": "resonance (Hz)",
          "keq": "Keq (N·m/rad)", "damping_ratio": "damping ratio"}


def _json_ready(o):
    if isinstance(o, dict):
        return {str(k): _json_ready(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_json_ready(v) for v in o]
    if isinstance(o, np.generic):
        o = o.item()
    return None if isinstance(o, float) and not math.isfinite(o) else o


def _safe_name(vehicle: str) -> str:
    return "".join(c if c.isalnum() or c in "-_." else "_" for c in vehicle) or "_"


def plot_vehicle(path, vehicle: str, rows: list[dict], entry: dict) -> None:
    """The four quantities over the start index: accepted starts, the fit (line, or line and
    step), the step's position; a flagged vehicle's points after the baseline in red."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    series = vehicle_series(rows)[0]
    fig, axes = plt.subplots(len(QUANTITIES), 1, figsize=(8, 9), sharex=True)
    for ax, q in zip(axes, QUANTITIES):
        x, y = series[q]
        t = entry["tests"].get(q)
        ax.plot(x, y, ".", color="0.35", ms=4)
        if t is not None and x.size:
            b = t["per_1000_starts"] / 1e3
            fit = t["intercept"] + b * x
            if entry["step_at"] is not None and "size" in t["step"]:
                fit = fit + t["step"]["size"] * (x >= entry["step_at"])
            ax.plot(x, fit, "-", color="C0", lw=1.5,
                    label=f"{t['per_1000_starts']:.3g} ± {t['sigma']:.2g} /1000 starts")
            if entry["flag"] == "drift" and t["drift"]["flagged"]:
                m = t["drift"]["n_recent"]
                ax.plot(x[-m:], y[-m:], ".", color="C3", ms=5, label=f"last {m} starts (drifted)")
            if entry["flag"] == "step" and t["step"]["flagged"]:
                after = x >= entry["step_at"]
                ax.plot(x[after], y[after], ".", color="C3", ms=5, label="after the step")
            ax.legend(fontsize=7, loc="best")
        if entry["step_at"] is not None:
            ax.axvline(entry["step_at"], color="C3", ls="--", lw=1)
        ax.set_ylabel(LABELS[q], fontsize=8)
        ax.grid(alpha=0.3)
    axes[-1].set_xlabel("start index")
    fig.suptitle(f"{vehicle}: {entry['flag'] or 'no change'} ({entry['n_starts']} starts, "
                 f"{entry['n_skipped']} skipped)", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)


def plot_fleet(path, result: dict) -> None:
    """Every vehicle's relative slope (% per 1000 starts, ±2σ) of Keq and the natural frequency,
    coloured by flag."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    ids = list(result["vehicles"])
    colours = {"drift": "C1", "step": "C3", None: "C0"}
    fig, axes = plt.subplots(1, 2, figsize=(11, max(3.0, 0.25 * len(ids) + 1.5)), sharey=True)
    for ax, q in zip(axes, ("keq", "natural_frequency_hz")):
        for i, v in enumerate(ids):
            e = result["vehicles"][v]
            s = e["slopes"].get(q)
            base = e["tests"].get(q, {}).get("drift", {}).get("baseline")
            if not s or not base:
                continue
            rel, err = 100 * s["per_1000_starts"] / base, 200 * s["sigma"] / abs(base)
            ax.errorbar(rel, i, xerr=err, fmt="o", color=colours[e["flag"]], ms=4, capsize=2)
        ax.axvline(0, color="0.5", lw=0.8)
        ax.set_xlabel(f"{LABELS[q]}: % per 1000 starts (±2σ)", fontsize=8)
        ax.grid(alpha=0.3)
    axes[0].set_yticks(range(len(ids)))
    axes[0].set_yticklabels([f"{v} ({result['vehicles'][v]['flag'] or '-'})" for v in ids], fontsize=7)
    axes[0].invert_yaxis()
    fig.suptitle("fleet: slope per vehicle (orange drift, red step)", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)


def report_markdown(result: dict) -> str:
    fa, counts = result["false_alarm_rate"], result["counts"]
    lines = ["# Damper trend per vehicle", "",
             f"{counts['vehicles']} vehicles, {counts['rows']} starts ({counts['skipped']} skipped: not "
             f"accepted or failed); flagged: {counts['drift']} drift, {counts['step']} step.", "",
             f"False-alarm rate: {fa['per_vehicle']:.2g} per vehicle ({fa['per_test']:.2g} per test, "
             f"{len(QUANTITIES)} quantities × {TESTS_PER_QUANTITY} tests), at most {fa['fleet_bound']:.2g} "
             f"for at least one false flag in the fleet, under the measured start-to-start noise.", "",
             "![fleet](fleet.png)", "", "## Flagged vehicles", ""]
    flagged = {v: e for v, e in result["vehicles"].items() if e["flag"]}
    if not flagged:
        lines.append("None.")
    for v, e in flagged.items():
        at = f" at start {e['step_at']}" if e["step_at"] is not None else ""
        lines += [f"### {v}: {e['flag']}{at}", "", f"![{v}]({_safe_name(v)}.png)", ""]
        lines += [f"- {r}" for r in e["reasons"]]
        lines += ["", "| quantity | slope per 1000 starts | σ | % per 1000 starts |", "|---|---|---|---|"]
        for q, s in e["slopes"].items():
            rel = s.get("relative_per_1000_starts")
            lines.append(f"| {q} | {s['per_1000_starts']:.4g} | {s['sigma']:.3g} | "
                         f"{'' if rel is None else f'{100 * rel:+.2f}'} |")
        lines.append("")
    lines += ["## All vehicles", "", "| vehicle | flag | starts | skipped | Keq % per 1000 starts (σ) |",
              "|---|---|---|---|---|"]
    for v, e in result["vehicles"].items():
        s, base = e["slopes"].get("keq"), e["tests"].get("keq", {}).get("drift", {}).get("baseline")
        keq = f"{100 * s['per_1000_starts'] / base:+.2f} ({100 * s['sigma'] / abs(base):.2f})" if s and base else ""
        lines.append(f"| {v} | {e['flag'] or ''} | {e['n_starts']} | {e['n_skipped']} | {keq} |")
    return "\n".join(lines) + "\n"


def write_report(rows, out_dir, config: TrendConfig = TrendConfig()) -> dict:
    """``analyse(rows)`` into out_dir: trend.json, <vehicle>.png per vehicle, fleet.png,
    report.md.  Returns the result."""
    from pathlib import Path
    import json
    rows = list(rows)
    result = analyse(rows, config)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    (out / "trend.json").write_text(json.dumps(_json_ready(result), indent=1, allow_nan=False), encoding="utf-8")
    by_vehicle: dict[str, list] = {}
    for r in rows:
        by_vehicle.setdefault(str(r.get("vehicle")), []).append(r)
    for v, entry in result["vehicles"].items():
        plot_vehicle(out / f"{_safe_name(v)}.png", v, by_vehicle[v], entry)
    plot_fleet(out / "fleet.png", result)
    (out / "report.md").write_text(report_markdown(result), encoding="utf-8")
    return result
