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


def summary_rows(results, default):
    """(quantity, truth, ours mean | max, target, paper, verdict) rows."""
    rows = [("quantity", "truth", "ours: mean / max (n)", "target", "paper", "verdict")]
    for key, label, truth, lim_mean, lim_max, paper, runs in (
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
            ("inertia_ice", "J_ICE, clean", "eq. 6", 5.0, None, "7.15 %", "clean_100")):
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


# Why a row misses its target (measured; the code comments named hold the numbers).
GAP_CAUSES = {
    "resonance frequency, 100 Hz, clean": "on one drivetrain the CWT peak of the ESKF's elastic torque "
        "T(θ̂) sits just above the true damper torque's (which carries C·θ̇ as well); the cause is not "
        "isolated further",
    "resonance frequency, 100 Hz, noisy": "the 9.75 Hz drivetrain: its true torque has three near-equal "
        "scalogram peaks (7.3, 8.7 and 11.5 Hz, 17-20 N·m), and which is highest changes with the noise "
        "seed; the estimate's and the truth's can differ (every other start is within 2 %)",
    "resonance frequency, 200 Hz, noisy": "the same 9.75 Hz drivetrain (its three peaks): the 4 starts "
        "of 150 beyond 1 % are all its own, every other drivetrain's are within 1 %",
    "natural frequency, 100 Hz, noisy": "it follows the learned set's scatter, which the unmeasured ISG "
        "torque causes (10 seeds × 15 drivetrains: 1.36 % with the disturbance alone, 0.55 % with the "
        "speed noise alone)",
    "damper-torque RMSE % of peak, noise + disturbance": "mostly the unmeasured ISG torque (1.48 % with "
        "it alone, 0.96 % with the speed noise alone, 10 seeds), and a Q/R trade-off: the tunings that "
        "bring the noisy RMSE under 1.5 % raise the clean one above 1 % (ecu/eskf.py, tuning notes)",
    "J_ISG, noisy": "the unmeasured ISG torque (20 Hz low-passed, 2 N·m σ) is a coloured equation error "
        "of the ISG-side regression that the drivetrain responds to, so it correlates with the angle "
        "regressors (10 seeds: J_ISG 2.63 %, Keq 3.28 % with it alone; 0.86 / 0.81 % with the speed "
        "noise alone); the clean runs meet it",
    "Keq, noisy": "as for J_ISG (the same regression)",
    "RMSE after learning from 20 % off vs true params": "the learned i is ~0.004 % off (the sweep's "
        "clean i error is 0.004-0.005 %), and the ESKF is that sensitive to i: the twist integrates "
        "ω_ISG·Δ(1/i) and the filter puts the ISG-side residual on the ISG speed, not the twist, which "
        "shifts its idle torque by ~1.2 N·m (a twist-rate bias state did not help: 4.31 → 4.29 N·m "
        "at the time); with i exact, the learned Keq, J_ISG and J_ICE give 4.04 against 4.01 N·m "
        "(+0.7 %)",
}


def gaps(rows) -> list[str]:
    """One line per summary row that misses its target: by how much (the verdict) and why."""
    out = []
    for label, _truth, ours, _target, _paper, verdict in rows[1:]:
        if "not met" in verdict:
            why = GAP_CAUSES.get(label, "cause not analysed")
            out.append(f"- **{label}** ({verdict.replace('**', '')}; ours {ours}): {why}.")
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
         *(["Where a target is missed, and why:", "", *gaps(summary_rows(results, default)), ""]
           if gaps(summary_rows(results, default)) else []),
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
