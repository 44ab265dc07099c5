"""Foreign drivetrains: the learning on logs of a simulator this project did not write.

    python -m tools.paper.foreign [DIR] [--out reports/foreign.md] [--json PATH]

DIR (default ../shared/foreign-sim) holds <log>.truth.json files beside their logs and DBCs (the
folder's README defines them).  Every log is analysed twice with tools.analyze's API:
  informed  --params with the vehicle's design data exact (backlash, damper stages, damper
            damping, ISG drag, gear ratio) and Keq, J_ISG, J_ICE 20 % low (a CAD estimate);
  blind     the log, the DBC and the mapping only (ecu.identify).
Per start: resonance vs the true torque's CWT peak, natural frequency vs the 6-DOF mode 2, the
learned Keq / J_ISG / i / J_ICE vs the eq.-6 reduction; a value that is not reported, or learned
parameters that were not accepted, count as 100 % (as the issue's targets count them).  The
report lists every start that misses a target with the reasons the analysis gave.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
QUANTITIES = ("resonance", "natural", "keq", "inertia_isg", "gear_ratio", "inertia_ice")
LABEL = {"resonance": "resonance", "natural": "natural freq.", "keq": "Keq", "inertia_isg": "J_ISG",
         "gear_ratio": "i", "inertia_ice": "J_ICE"}
# issue 15's targets: mean |error| % per quantity (natural frequency also its max), starts learned
TARGETS = {"informed": {"resonance": 1.0, "natural": 1.0, "keq": 3.0, "inertia_isg": 2.0, "gear_ratio": 0.05,
                        "inertia_ice": 5.0, "natural_max": 2.0, "learned": 0.9},
           "blind": {"resonance": 2.0, "natural": 2.0, "keq": 5.0, "inertia_isg": 5.0, "gear_ratio": 0.1,
                     "inertia_ice": 10.0, "learned": 0.8}}


# what the accepted-but-off starts have in common, measured on these logs (the analysis cannot say
# it per start: it does not know the truth)
KNOWN = (
    "- **J_ISG low by 2-10 %: the reduction, not the estimate.** The eq.-6 reduction lumps J3 on the ISG side; "
    "here J3 sits between the damper and a shaft softer than the damper (Keq/K2 = 0.1-0.8), so it moves with "
    "the engine and the ISG's speed does not see it. The simulator's own 1 kHz signals, fitted with "
    "J·ω̇_ISG = T_ISG + T_damper/i − Ce6·ω_ISG, give J_ISG 0.2-0.3 % low on the 2-DOF-like drivetrains "
    "(J3 ≈ 0) and 2-7 % low on the others; J3 is not observable from the two speeds.",
    "- **Timing between the two senders**: the EMS frames reach the log ~0.2 ms later after their sample "
    "than the MCU's (lower envelopes of the latencies 0.57 against 0.38 ms), which the timestamps cannot "
    "tell; 0.3 ms moves Keq by ~12 % on a 15 Hz drivetrain. With two senders the learning fits it and takes "
    "i from the speeds' ratio (the free α/β had absorbed part of the timing: i 0.17 % off, max 0.66); "
    "`--no-estimate-timing` trusts the timestamps: informed Keq 3.30 %, J_ISG 4.03 %, natural 1.41 % instead of "
    "2.10 / 3.82 / 0.92; blind Keq 3.76, J_ISG 3.24, natural 1.43 instead of 1.84 / 4.28 / 1.69. The fitted "
    "timing is 0.17-0.22 ± 0.01 ms on the clean starts (the true offset, from the truth's latencies: 0.19 ms in "
    "every log); where the data pin it down badly it is pulled towards 0 by its prior (the timestamps' spread), "
    "and the natural frequency follows it: on the 20 Hz drivetrain without noise 0 / 0.19 / 0.33 ms give "
    "−0.03 / −2.6 / −4.4 % (J_ISG −4.4 / +0.2 / +3.7 %), so J_ISG's reduction gap and the timing are not "
    "separable from one start.",
    "- **Noise, not the method, holds the rest**: noise-free copies of the 10 noisy logs (the truth's "
    "expected frame values, re-encoded) give informed natural frequency 0.93 % mean over their 14 starts "
    "(before the no-backlash rows below); the largest misses are noisy one-start logs.",
    "- **No backlash in the design data, no flank rule**: without lash the chain law holds through zero "
    "torque, so every unfired row enters the ISG fit (AnalysisConfig.loaded_min_nm's note): informed "
    "natural frequency 1.20 → 0.92 %, Keq 2.19 → 2.10, J_ISG 4.17 → 3.82, J_ICE 3.89 → 3.16.",
    "- **The natural frequency's floor**: the 2-DOF model with the exact reduced parameters is 0.80 % "
    "(max 1.93) off the 6-DOF mode 2 on these starts.",
    "- **White speed noise** (0.2-1.0 rad/s per sample): its integral, the angle, random-walks, an "
    "errors-in-variables error in the twist that the least squares does not model (our plant's sensor "
    "model jitters the angle instead, which stays bounded); the noisy starts scatter most.",
)


def informed_params(truth: dict, off: float = 0.8) -> dict:
    p6, s0 = truth["params_6dof"], truth["starts"][0]
    return dict(keq=s0["keq"] * off, gear_ratio=s0["gear_ratio"], inertia_isg=s0["inertia_isg"] * off,
                inertia_ice=s0["inertia_ice"] * off, backlash_angle=p6["theta_g"], damper_limit_angle=p6["theta_d"],
                damper_stiffness_stage1=p6["K23_1"], damper_stiffness_stage2=p6["K23_2"],
                damper_damping=p6["C23"], isg_damping=p6["Ce6"])


def _error(value, true) -> float:
    return min(abs(value / true - 1) * 100, 100.0) if isinstance(value, (int, float)) and math.isfinite(value) \
        else 100.0


def evaluate(folder: Path, mode: str) -> list[dict]:
    """One row per true start: the errors (%), whether it was learned, the reasons, the CPU time."""
    import warnings

    from tools.analyze import analyze_logs
    rows = []
    for path in sorted(folder.glob("*.truth.json")):
        truth = json.loads(path.read_text())
        params = informed_params(truth) if mode == "informed" else None
        t0 = time.process_time()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            result = analyze_logs(str(folder / truth["log_file"]), str(folder / Path(truth["dbc"]).name),
                                  truth["mapping"], params)
        cpu = time.process_time() - t0
        starts = result.starts
        for k, true in enumerate(truth["starts"]):
            near = [s for s in starts if abs(s.t_start - true["t_start"]) < 1.0]
            got = near[0] if near else (starts[k] if len(starts) == len(truth["starts"]) else None)
            d = got.to_dict() if got else {}
            learned = bool(d.get("params_accepted"))
            err = {"resonance": _error(d.get("resonance_frequency_hz"), true["f_res_true_torque_cwt"]),
                   "natural": _error(d.get("natural_frequency_hz"), true["f2_eigen_stage2"])}
            for q in ("keq", "inertia_isg", "gear_ratio", "inertia_ice"):
                err[q] = _error(d.get(q), true[q]) if learned else 100.0
            rows.append({"log": truth["name"], "start": k + 1, "learned": learned, "errors": err,
                         "reasons": d.get("reasons", ["no start found"] if not got else []),
                         "model_source": d.get("model_source"), "cpu_s_per_start": cpu / max(len(truth["starts"]), 1),
                         "analysis_ms": d.get("analysis_ms")})
    return rows


def summary(rows: list[dict], mode: str) -> dict:
    e = {q: np.array([r["errors"][q] for r in rows]) for q in QUANTITIES}
    out = {q: (float(v.mean()), float(v.max())) for q, v in e.items()}
    out["learned"] = (sum(r["learned"] for r in rows), len(rows))
    return out


def _verdict(ok: bool, by: float) -> str:
    return "met" if ok else f"**not met** (+{by:.2f})"


def markdown(results: dict, folder: Path) -> str:
    lines = ["# Foreign drivetrains", "",
             f"`python -m tools.paper.foreign {folder}`: {sum(len(r) for r in results.values()) // 2} starts of an "
             "independent 6-DOF simulator (its own integrator, engine, ISG speed loop, sensors and bus; a foreign DBC). "
             "Mean / max |error| %; a value not reported, or learned parameters not accepted, count as 100 %.", ""]
    for mode, rows in results.items():
        s, tg = summary(rows, mode), TARGETS[mode]
        lines += [f"## {mode}", "", "| quantity | mean / max % | target (mean) | verdict |", "|---|---|---|---|"]
        for q in QUANTITIES:
            mean, mx = s[q]
            verdict = _verdict(mean <= tg[q], mean - tg[q])
            if q == "natural" and "natural_max" in tg:
                verdict += ", max " + _verdict(mx <= tg["natural_max"], mx - tg["natural_max"])
            lines.append(f"| {LABEL[q]} | {mean:.2f} / {mx:.2f} | ≤ {tg[q]:g} | {verdict} |")
        n, total = s["learned"]
        lines.append(f"| starts learned | {n}/{total} | ≥ {100 * tg['learned']:.0f} % | "
                     f"{_verdict(n >= tg['learned'] * total, 100 * (tg['learned'] - n / total))} |")
        cpu = [r["cpu_s_per_start"] for r in rows]
        lines += ["", f"CPU per start (whole log read and analysed, one process): mean {np.mean(cpu):.2f} s, "
                      f"max {np.max(cpu):.2f} s.", "",
                  "| log | start | source | learned | " + " | ".join(LABEL[q] for q in QUANTITIES) + " | reasons |",
                  "|---|---|---|---|" + "---|" * len(QUANTITIES) + "---|"]
        for r in rows:
            miss = [q for q in QUANTITIES if r["errors"][q] > tg[q]]
            lines.append(f"| {r['log']} | {r['start']} | {r['model_source'] or '–'} | {'yes' if r['learned'] else 'no'} | "
                         + " | ".join(("**%.2f**" if q in miss else "%.2f") % r["errors"][q] for q in QUANTITIES)
                         + " | " + ("; ".join(r["reasons"]) or "–") + " |")
        lines.append("")
    lines += ["## Where the misses come from (measured)", "", *KNOWN, ""]
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m tools.paper.foreign", description=__doc__.split("\n")[0])
    p.add_argument("folder", nargs="?", default=str(ROOT.parent / "shared" / "foreign-sim"), metavar="DIR")
    p.add_argument("--out", default=str(ROOT / "reports" / "foreign.md"), metavar="PATH")
    p.add_argument("--json", metavar="PATH", help="the rows and summaries as JSON")
    args = p.parse_args(argv)
    folder = Path(args.folder)
    if not any(folder.glob("*.truth.json")):
        print(f"error: {folder}: no <log>.truth.json files", file=sys.stderr)
        return 2
    results = {mode: evaluate(folder, mode) for mode in ("informed", "blind")}
    Path(args.out).write_text(markdown(results, folder), encoding="utf-8")
    if args.json:
        Path(args.json).write_text(json.dumps({m: {"rows": r, "summary": summary(r, m)} for m, r in results.items()},
                                              indent=1), encoding="utf-8")
    for mode, rows in results.items():
        s = summary(rows, mode)
        print(f"{mode}: learned {s['learned'][0]}/{s['learned'][1]}; mean/max % "
              + ", ".join(f"{LABEL[q]} {s[q][0]:.2f}/{s[q][1]:.2f}" for q in QUANTITIES))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
