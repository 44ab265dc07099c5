"""Markdown rendering of the accuracy report (tools.paper)."""
from __future__ import annotations

import math
import time

from plant.model import critical_speeds_rpm, drivetrain_mode, natural_frequencies, reduce_to_2dof

PAPER_TABLE2 = {1: 13.6398, 2: 14.534}


def _stats(rows, key):
    import numpy as np

    v = np.array([r.get(key, math.nan) for r in rows], float)
    ok = v[np.isfinite(v)]
    if ok.size == 0:
        return math.nan, math.nan, 0, v.size
    return float(np.mean(np.abs(ok))), float(np.max(np.abs(ok))), int(ok.size), int(v.size)


def _f(x, nd=2):
    return "–" if x is None or (isinstance(x, float) and not math.isfinite(x)) else f"{x:.{nd}f}"


def _met(value, limit):
    if value is None or not math.isfinite(value):
        return "n/a"
    return "met" if value <= limit else f"**not met** (+{value - limit:.2f})"


# (key, quantity, truth, mean target, max target, paper, run) of each summary row
SUMMARY = (
    ("resonance_vs_true_torque", "resonance frequency, 100 Hz, clean", "true-torque CWT peak", 0.5, 1.0, "–", "clean_100"),
    ("resonance_vs_true_torque", "resonance frequency, 100 Hz, noisy", "true-torque CWT peak", 0.5, 1.0, "–", "noisy_100"),
    ("resonance_vs_true_torque", "resonance frequency, 200 Hz, noisy", "true-torque CWT peak", 0.5, 1.0, "–", "noisy_200"),
    ("resonance_vs_true_torque", "resonance frequency, 50 Hz, clean", "true-torque CWT peak", 1.0, None, "–", "clean_50"),
    ("paper_rule_vs_true_torque", "paper's midpoint rule, 50 Hz", "true-torque CWT peak", 1.0, None, "–", "clean_50"),
    ("resonance_vs_eigen", "resonance peak vs eigenfrequency, 100 Hz", "6-DOF eigen", None, None, "1.1 % (one case)", "clean_100"),
    ("natural_vs_eigen", "natural frequency, 100 Hz, noisy", "6-DOF eigen", 1.0, 2.0, "1.1 % (one case)", "noisy_100"),
    ("natural_vs_eigen", "natural frequency, 100 Hz, clean", "6-DOF eigen", 1.0, 2.0, "1.1 % (one case)", "clean_100"),
    ("damping_vs_eigen", "damping ratio, 100 Hz, clean", "6-DOF eigen", None, None, "–", "clean_100"),
    ("rmse_pct_of_peak", "damper-torque RMSE % of peak, clean", "true damper torque", 1.0, None, "2.08 N·m", "clean_100"),
    ("rmse_pct_of_peak", "damper-torque RMSE % of peak, noise + disturbance", "true damper torque", 1.5, None, "2.28 N·m", "noisy_100"),
    ("keq", "Keq, noisy", "eq. 6 (stage 2)", 3.0, None, "3.06 %", "noisy_100"),
    ("inertia_isg", "J_ISG, noisy", "eq. 6", 1.5, None, "1.37 %", "noisy_100"),
    ("gear_ratio", "i, noisy", "eq. 6", 0.05, None, "0.05 %", "noisy_100"),
    ("inertia_ice", "J_ICE, noisy", "eq. 6", 5.0, None, "7.15 %", "noisy_100"),
    ("keq", "Keq, clean", "eq. 6 (stage 2)", 3.0, None, "3.06 %", "clean_100"),
    ("inertia_isg", "J_ISG, clean", "eq. 6", 1.5, None, "1.37 %", "clean_100"),
    ("gear_ratio", "i, clean", "eq. 6", 0.05, None, "0.05 %", "clean_100"),
    ("inertia_ice", "J_ICE, clean", "eq. 6", 5.0, None, "7.15 %", "clean_100"),
)


def summary_rows(results, default):
    """(quantity, truth, ours mean | max, target, paper, verdict) rows."""
    rows = [("quantity", "truth", "ours: mean / max (n)", "target", "paper", "verdict")]
    for key, label, truth, lim_mean, lim_max, paper, runs in SUMMARY:
        mean, mx, n, total = _stats(results[runs], key)
        verdict = [v for v in (_met(mean, lim_mean) if lim_mean else None,
                               _met(mx, lim_max) if lim_max else None) if v]
        suffix = "" if key.startswith("rmse") or key == "damping_vs_eigen" else " %"
        unit = "%" if key.startswith("rmse") else ""
        rows.append((label, truth, f"{_f(mean)} / {_f(mx)}{suffix}{unit} ({n}/{total})",
                     (f"≤ {lim_mean}" + (f" mean, ≤ {lim_max} max" if lim_max else "")) if lim_mean else "–",
                     paper, ", ".join(verdict)))
    if "consistent" in default:
        clean = default["consistent"]["2-DOF-consistent"]["clean"]
        worst = max(_stats(clean, k)[1] for k in ("keq", "inertia_isg", "gear_ratio", "inertia_ice"))
        rows.append(("learned parameters, 2-DOF-consistent plant, clean (max of the four)", "eq. 6",
                     f"{_f(worst)} %", "≤ 0.5", "–", _met(worst, 0.5)))
    lr = default["learning"]
    within = 100.0 * (lr["learned_rmse"] / lr["true_rmse"] - 1.0)
    rows.append(("RMSE after learning from 20 % off vs true params", "RMSE with true parameters",
                 f"{lr['fixed_rmse']:.2f} → {lr['learned_rmse']:.2f} N·m (true {lr['true_rmse']:.2f}; {within:+.1f} %)",
                 "within 5 %", "15.99 → 2.36 N·m", _met(abs(within), 5.0)))
    return rows


# Why a row misses its target (the cause; gaps() adds the measured breakdown of this run).
GAP_CAUSES = {
    "resonance frequency, 100 Hz, clean": "cause not isolated",
    "resonance frequency, 100 Hz, noisy": "the 9.75 Hz drivetrain: its true torque has several "
        "near-equal scalogram peaks (7.3, 8.4-8.8, 10.9, 11.5-11.8 Hz, 16-21 N·m), and which one is "
        "highest changes with the noise seed, for the truth as for the estimate (whose amplitudes are "
        "within ~1 N·m of the truth's); where the two pick different peaks the error is 10-40 %",
    "resonance frequency, 200 Hz, noisy": "as at 100 Hz: the 9.75 Hz drivetrain's near-equal peaks",
    "paper's midpoint rule, 50 Hz": "the paper's rule returns the midpoint of the peak bin and its larger "
        "neighbour (bins 4.7 % apart at VPO 15), with no refinement; it is reported for comparison",
    "natural frequency, 100 Hz, noisy": "it follows the learned set's scatter (below), which the "
        "unmeasured ISG torque causes more than the speed noise",
    "damper-torque RMSE % of peak, noise + disturbance": "mostly the unmeasured ISG torque, and a Q/R "
        "trade-off (ecu/eskf.py, tuning notes)",
    "J_ISG, noisy": "the unmeasured ISG torque (20 Hz low-passed, 2 N·m σ) is a coloured equation error "
        "of the ISG-side regression that the drivetrain (and the ISG's speed loop) responds to, so it "
        "correlates with the regressors (a bias of about −1 % under noise, against −0.35 % clean) and "
        "scatters the estimate; the clean runs meet the target",
    "Keq, noisy": "as for J_ISG (the same regression)",
    "RMSE after learning from 20 % off vs true params": "the ESKF is sensitive to a gear-ratio error "
        "of a few ppm (the twist integrates ω_ISG·Δ(1/i))",
}
CAUSE_RUNS = (("disturbance_only_100", "the ISG disturbance alone"), ("speed_noise_only_100", "the speed noise alone"))


def _by_drivetrain(rows, key):
    """{mode Hz: |errors| of its starts} (starts with a value only)."""
    import numpy as np

    out = {}
    for r in rows:
        v = r.get(key, math.nan)
        if v is not None and math.isfinite(v):
            out.setdefault(round(r["f_eigen"], 2), []).append(abs(v))
    return {f: np.asarray(v) for f, v in sorted(out.items())}


def breakdown(results, key, runs, lim_mean, lim_max) -> str:
    """Where a row's misses lie, measured on this run: the starts beyond the max target by
    drivetrain, the drivetrains whose own mean exceeds the mean target, the rest, and (noisy
    rows) each half of the noise alone."""
    import numpy as np

    per = _by_drivetrain(results[runs], key)
    if not per:
        return ""
    parts = []
    allv = np.concatenate(list(per.values()))
    if lim_max is not None and allv.max() > lim_max:
        beyond = sorted(((int(np.sum(v > lim_max)), f) for f, v in per.items() if np.any(v > lim_max)), reverse=True)
        rest = np.concatenate([v for f, v in per.items() if all(f != g for _, g in beyond)] or [np.zeros(0)])
        parts.append(f"{int(np.sum(allv > lim_max))} of {allv.size} starts beyond {lim_max} %, on "
                     + (f"{len(beyond)} of {len(per)} drivetrains: " if len(beyond) > 1 else "")
                     + ", ".join(f"the {f:.2f} Hz drivetrain ({n}, up to {per[f].max():.2f} %)" for n, f in beyond[:4])
                     + (", …" if len(beyond) > 4 else "")
                     + (f"; the other drivetrains' mean / max {rest.mean():.2f} / {rest.max():.2f} %" if rest.size else ""))
    if lim_mean is not None and allv.mean() > lim_mean:
        worse = sorted(((v.mean(), f) for f, v in per.items() if v.mean() > lim_mean), reverse=True)
        rest = np.concatenate([v for f, v in per.items() if v.mean() <= lim_mean] or [np.zeros(0)])
        parts.append(f"mean over its starts above {lim_mean} % on {len(worse)} of {len(per)} drivetrains ("
                     + ", ".join(f"{f:.2f} Hz {m:.2f} %" for m, f in worse[:6]) + (", …" if len(worse) > 6 else "")
                     + ")" + (f", the other {len(per) - len(worse)}: {rest.mean():.2f} %" if rest.size else ""))
    if runs == "noisy_100":
        alone = [f"{what} {_stats(results[r], key)[0]:.2f} %" for r, what in CAUSE_RUNS if r in results]
        if alone:
            parts.append("with " + ", with ".join(alone))
    return "; ".join(parts)


def gaps(results, default) -> list[str]:
    """One line per summary row that misses its target: by how much (the verdict), why, and
    where (breakdown, measured on this run)."""
    spec = {label: (key, runs, lim_mean, lim_max) for key, label, _t, lim_mean, lim_max, _p, runs in SUMMARY}
    out = []
    for label, _truth, ours, _target, _paper, verdict in summary_rows(results, default)[1:]:
        if "not met" in verdict:
            why = GAP_CAUSES.get(label, "cause not analysed")
            where = breakdown(results, *spec[label]) if label in spec else ""
            out.append(f"- **{label}** ({verdict.replace('**', '')}; ours {ours}): {why}"
                       + (f".  Measured: {where}" if where else "") + ".")
    return out


def _table(rows):
    head, *body = rows
    out = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    out += ["| " + " | ".join(str(c) for c in r) + " |" for r in body]
    return "\n".join(out)


def render(params, dts, seeds, results, default, figures, elapsed) -> str:
    dt = params.drivetrain
    f1, f2 = natural_frequencies(dt, 1), natural_frequencies(dt, 2)
    mode = drivetrain_mode(dt)
    red = reduce_to_2dof(dt)
    fig = lambda key, title: f"\n![{title}]({figures[key]})\n" if key in figures else ""
    L = ["# Accuracy report: the paper's experiments with our plant and ECU",
         "",
         f"Generated by `python -m tools.paper` on {time.strftime('%Y-%m-%d')} in {elapsed:.0f} s: "
         f"{len(dts)} drivetrains (damper mode {min(drivetrain_mode(p.drivetrain).natural_frequency_hz for p in dts):.1f}–"
         f"{max(drivetrain_mode(p.drivetrain).natural_frequency_hz for p in dts):.1f} Hz) × {len(seeds)} noise seeds; "
         "noise = 0.5 rpm σ on both speeds (angle jitter at the interval edges, as a tooth-timing sensor has; see plant.simulate.Disturbances) + 2 N·m σ unmeasured ISG torque (our Fig. 11 analogue). "
         "Errors are |ours/truth − 1| in % against the named truth; the first start of each run "
         "(ECU with the eq.-6 parameters) unless stated.",
         "", "## Summary", "", _table(summary_rows(results, default)), "",
         *(["Where a target is missed, and why:", "", *gaps(results, default), ""]
           if gaps(results, default) else []),
         "Resonance truth: the CWT (same wavelet, VPO, detrend and COI as the ECU) of the plant's true "
         "damper torque over the ECU's start window.  The transient peak is not the natural frequency: "
         "see the 'resonance peak vs eigenfrequency' row.  Keq truth: the eq.-6 reduction in damper "
         "stage 2 (the chain runs in stage 2 while cranking, where the learning takes its rows).",
         "", "## 1. Table 2 — natural frequencies (default drivetrain)", "",
         "| stage | ours (Hz) | paper (Hz) |", "|---|---|---|",
         f"| 1 (0–0.08 rad) | {', '.join(f'{v:.2f}' for v in f1[1:])} | 13.6398, … |",
         f"| 2 (> 0.08 rad) | {', '.join(f'{v:.2f}' for v in f2[1:])} | 14.534, … |", "",
         f"Second-order critical speed: {critical_speeds_rpm(dt, 2.0, 2)[0]:.1f} rpm (paper 436 rpm).  "
         f"Damped mode: {mode.natural_frequency_hz:.3f} Hz, ζ = {mode.damping_ratio:.4f}.  "
         f"eq.-6 reduction: Keq {red.keq:.1f} N·m/rad, i {red.gear_ratio}, J_ISG {red.inertia_isg:.5f}, "
         f"J_ICE {red.inertia_ice:.4f} kg·m², 2-DOF frequency {red.natural_frequency_hz:.3f} Hz.",
         fig("fig5", "start-up response"),
         "## 3. Fig. 8 — fixed-parameter ESKF with one parameter off (RMSE, N·m)", "",
         "| parameter | −20 % | −10 % | +10 % | +20 % |", "|---|---|---|---|---|"]
    for name, row in default["fig8"].items():
        cells = [f"{rmse:.2f}" + ("" if valid else " (invalid)") for rmse, valid in row.values()]
        L.append(f"| {name} | " + " | ".join(cells) + " |")
    L += ["", "'invalid': the estimate hit the physical twist limit and was flagged (EstimateValid = 0). "
          "A wrong gear ratio makes ω_ISG/i disagree with ω_ICE: the twist integral runs away, which "
          "no observer of this model can absorb; the paper's Fig. 8 shows a mild effect, ours does not.",
          "", "## 4. Figs. 10/12 — ESKF against a fixed-gain baseline (first start, RMSE N·m)", "",
          "| | ESKF (ours) | ESKF as printed (Euler, point speeds, linear chain) | Luenberger (LQE gain, no disturbance state) |",
          "|---|---|---|---|"]
    for label, key in (("clean", "observers_clean"), ("noise + disturbance", "observers_noisy")):
        o = default[key]
        L.append(f"| {label} (peak {o['peak_nm']:.0f} N·m) | {o['eskf']:.2f} | {o['eskf_paper']:.2f} | {o['luenberger']:.2f} |")
    L += ["", "Paper: ESKF 2.08 / 2.28 N·m, LMI observer 7.3 / 10.16 N·m.  The baseline stands in for the "
          "paper's H2-optimal LMI observer (no SDP solver among our dependencies); both are fixed-gain "
          "observers without the extended state.", fig("fig10", "estimate and scalogram"),
          "", "## 5. Figs. 13/14, Table 3 — learning with all four parameters 20 % off", ""]
    lr = default["learning"]
    L += ["| | Keq | J_ISG | i | J_ICE |", "|---|---|---|---|---|",
          "| truth (eq. 6) | " + " | ".join(f"{lr['truth'][n]:.5g}" for n in ("keq", "inertia_isg", "gear_ratio", "inertia_ice")) + " |",
          "| learned | " + " | ".join(f"{lr['values'][n]:.5g}" for n in ("keq", "inertia_isg", "gear_ratio", "inertia_ice")) + " |",
          "| accuracy % | " + " | ".join(f"{lr['accuracy'][n]:.2f}" for n in ("keq", "inertia_isg", "gear_ratio", "inertia_ice")) + " |",
          "| paper accuracy % | 96.94 | 98.63 | 99.95 | 92.85 |", "",
          f"Damper-torque RMSE on the next start: fixed 20 %-off parameters {lr['fixed_rmse']:.2f} N·m "
          f"({'valid' if lr['fixed_valid'] else 'flagged invalid'}), learned {lr['learned_rmse']:.2f} N·m, "
          f"true parameters {lr['true_rmse']:.2f} N·m (paper: 15.99 → 2.36 N·m).  Convergence over the window:",
          "", "| t into window (s) | Keq | J_ISG | i | J_ICE |", "|---|---|---|---|---|"]
    for c in lr["convergence"][::2]:
        L.append(f"| {c['t']:.2f} | {_f(c['keq'], 1)} | {_f(c['inertia_isg'], 5)} | {_f(c['gear_ratio'], 4)} | {_f(c['inertia_ice'], 4)} |")
    L += [fig("fig13", "learning convergence"),
          "## 6. Figs. 15–18 — VPO and sample rate", "",
          "VPO sweep at 50 Hz (default drivetrain, first start):", "",
          "| VPO | ours (Hz) | paper rule (Hz) | paper band | our half-power band | true-torque peak (Hz) |",
          "|---|---|---|---|---|---|"]
    for vpo, ours, paper, pband, band, true in default["vpo"]:
        L.append(f"| {vpo} | {_f(ours, 3)} | {_f(paper, 3)} | [{_f(pband[0], 3)}, {_f(pband[1], 3)}] | "
                 f"[{_f(band[0], 2)}, {_f(band[1], 2)}] | {_f(true, 3)} |")
    L += ["", "Sample-rate sweep (VPO 15):", "", "| rate (Hz) | ours (Hz) | paper rule (Hz) | paper band | true-torque peak (Hz) |",
          "|---|---|---|---|---|"]
    for rate, ours, paper, pband, true in default["rate"]:
        L.append(f"| {rate} | {_f(ours, 3)} | {_f(paper, 3)} | [{_f(pband[0], 3)}, {_f(pband[1], 3)}] | {_f(true, 3)} |")
    L += ["", "The paper's rule returns the midpoint of two grid bins: every tone between ≈14.36 and "
          "15.04 Hz reads 14.698 Hz at 50 Hz / VPO 15; ours refines the peak between bins.",
          fig("fig16", "VPO and sample-rate sweeps"),
          "", "## 7. Beyond the paper — drivetrain sweep and noise seeds", "",
          "| run | resonance vs true peak % (mean / max) | natural freq vs eigen % | ζ vs eigen % | RMSE % of peak | Keq % | J_ISG % | i % | J_ICE % |",
          "|---|---|---|---|---|---|---|---|---|"]
    for name, rows in results.items():
        cells = []
        for key in ("resonance_vs_true_torque", "natural_vs_eigen", "damping_vs_eigen", "rmse_pct_of_peak",
                    "keq", "inertia_isg", "gear_ratio", "inertia_ice"):
            mean, mx, n, total = _stats(rows, key)
            cells.append(f"{_f(mean)} / {_f(mx)}" + (f" ({n}/{total})" if n < total else ""))
        L.append(f"| {name} | " + " | ".join(cells) + " |")
    L += ["", "disturbance_only_100, speed_noise_only_100: noisy_100 with one half of the noise "
          "(the 2 N·m ISG disturbance, or the 0.5 rpm speed noise), over half the seeds."]
    if "consistent" in default:
        L += ["", "Plants the 2-DOF model describes more exactly (default drivetrain otherwise; first start; "
              "noisy: mean / max over the seeds):", "",
              "| plant | run | Keq % | J_ISG % | i % | J_ICE % | natural freq vs eigen % | RMSE % of peak |",
              "|---|---|---|---|---|---|---|---|"]
        for name, runs in default["consistent"].items():
            for run, rows in runs.items():
                cells = []
                for key in ("keq", "inertia_isg", "gear_ratio", "inertia_ice", "natural_vs_eigen", "rmse_pct_of_peak"):
                    mean, mx, n, total = _stats(rows, key)
                    cells.append(_f(mean, 3) if total == 1 else f"{_f(mean)} / {_f(mx)}" + (f" ({n}/{total})" if n < total else ""))
                L.append(f"| {name} | {run} | " + " | ".join(cells) + " |")
        L += ["", "Linear damper: K23 stage 1 = stage 2, so Keq has one value and the eq.-6 reduction is exact "
              "for the damper.  2-DOF-consistent: also no gear lash, none of the dampings the learning does "
              "not model (damper, mesh, ISG), and the shafts 10× stiffer, so the plant is the 2-DOF model "
              "up to its high-frequency shaft modes."]
    L += ["", "(n/N): results reported for n of N starts; the others were rejected with a named reason "
          "(see the ECU's `reasons`).  Where a target is not met the summary says by how much; the "
          "known causes are documented in ecu/analysis.py and ecu/learning.py (50 Hz: the kernel "
          "quadrature of the angles underestimates Keq by ~5 % at ωT = 1.83).", ""]
    return "\n".join(L)
