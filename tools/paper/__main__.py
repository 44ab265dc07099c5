"""python -m tools.paper — rerun the paper's experiments with our plant and ECU code, side by side.

Writes reports/paper.md (+ PNG figures with matplotlib) and prints the summary table.  Every
number comes from the real plant (plant.simulate) feeding the real ECU pipeline (ecu.pipeline)
the frames the bus would carry (values at the DBC resolution); nothing is re-implemented.
Truths: the 6-DOF eigen-analysis (damper stage 2), the CWT of the plant's true damper torque
(same settings as the ECU), and the eq.-6 reduction (stage 2).  Deterministic (seeded).
"""
from __future__ import annotations

import argparse
import math
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import replace
from pathlib import Path

import numpy as np

from ecu.analysis import AnalysisConfig
from plant.model import drivetrain_mode, reduce_to_2dof
from plant.params import PlantParams
from plant.simulate import Disturbances
from tools.paper import experiments as ex
from tools.paper.experiments import NOISE

PARAMS = ("keq", "inertia_isg", "gear_ratio", "inertia_ice")


# the two halves of NOISE, for the report's cause runs
DISTURBANCE_ONLY = replace(NOISE, speed_noise_rpm=0.0)
SPEED_NOISE_ONLY = replace(NOISE, isg_disturbance_nm=0.0)


def _case(args):
    """One drivetrain × seed × rate: errors of the first start and the RMSE after learning.
    noise: True for NOISE, False for none, or a Disturbances (its seed is replaced)."""
    params, seed, cycle_s, noise = args
    if isinstance(noise, bool):
        noise = NOISE if noise else Disturbances()
    dist = replace(noise, seed=seed)
    res = ex.run_starts(params, starts=2, cycle_s=cycle_s, disturbances=dist)
    out = {"f_eigen": drivetrain_mode(params.drivetrain).natural_frequency_hz, "seed": seed}
    if not res:
        return out
    out.update(ex.errors(res[0], params))
    if len(res) > 1:
        out["rmse_second_pct"] = 100.0 * res[1].rmse / res[1].peak
    return out


def sweep(drivetrains, seeds, cycle_s, noise, workers=2):
    jobs = [(p, s, cycle_s, noise) for p in drivetrains for s in seeds]
    if workers > 1:
        with ProcessPoolExecutor(workers) as pool:
            return list(pool.map(_case, jobs, chunksize=4))
    return [_case(j) for j in jobs]


def fixed_parameter_rmse(params, fractions=(-0.2, -0.1, 0.1, 0.2)):
    """Fig. 8: RMSE of the fixed-parameter ESKF with one parameter off (first start)."""
    base = ex.observer_model(params)
    table = {}
    for name in PARAMS:
        row = {}
        for frac in fractions:
            model = base.scaled(**{name: 1.0 + frac})
            r = ex.run_starts(params, model=model, learn=False)[0]
            row[frac] = (r.rmse, bool(np.all(r.report.window.valid)))
        table[name] = row
    return table


def vpo_and_rate_sweeps(params):
    """Figs. 15-18: identified frequency vs VPO (50 Hz) and vs sample rate (VPO 15)."""
    vpo_rows, rate_rows = [], []
    r50 = ex.run_starts(params, cycle_s=0.02)[0]
    from ecu import cwt

    for vpo in (1, 2, 4, 6, 8, 10, 12, 15, 20, 25, 30, 35, 40, 45):
        est = cwt.find_resonance(r50.estimate, 50.0, vpo, f_min=5.0, f_max=18.5, detrend="highpass")
        true = cwt.find_resonance(r50.truth, 50.0, vpo, f_min=5.0, f_max=18.5, detrend="highpass")
        vpo_rows.append((vpo, est.frequency_hz, est.paper_frequency_hz, est.paper_band_hz, est.band_hz,
                         true.frequency_hz))
    for rate in (20, 25, 40, 50, 100, 200, 500, 1000):
        cfg = AnalysisConfig()
        r = ex.run_starts(params, cycle_s=1.0 / rate, config=cfg)
        if not r:
            rate_rows.append((rate, math.nan, math.nan, (math.nan, math.nan), math.nan))
            continue
        res = r[0].report.analysis.resonance
        rate_rows.append((rate, res.frequency_hz, res.paper_frequency_hz, res.paper_band_hz,
                          r[0].true_resonance.frequency_hz))
    return vpo_rows, rate_rows


def consistent_plants(params, seeds, workers=2) -> dict:
    """Plants the ECU's 2-DOF model describes (more) exactly: the linear damper (one stage, so
    the eq.-6 reduction has one Keq) and the 2-DOF-consistent plant (also no lash, no damping
    the learning does not model — damper, mesh, ISG — and shafts 10× stiffer).  First start,
    clean and over the noise seeds."""
    d = params.drivetrain
    linear = replace(d, K23_stage1=d.K23_stage2)
    consistent = replace(linear, backlash_angle=0.0, C23=0.0, C45=0.0, Ce6=0.0,
                         K12=10 * d.K12, K34=10 * d.K34, K45=10 * d.K45, K56=10 * d.K56)
    out = {}
    for name, dt in (("linear damper", linear), ("2-DOF-consistent", consistent)):
        p = replace(params, drivetrain=dt)
        out[name] = {"clean": sweep([p], [0], 0.01, False, 1), "noisy": sweep([p], seeds, 0.01, True, workers)}
    return out


def learning_experiment(params):
    """Figs. 13/14, Table 3: all four parameters 20 % off, then learned."""
    true_model = ex.observer_model(params)
    off = true_model.scaled(1.2, 1.2, 1.2, 1.2)
    fixed = ex.run_starts(params, model=off, starts=2, learn=False)
    learned = ex.run_starts(params, model=off, starts=2, learn=True)
    reference = ex.run_starts(params, model=true_model, starts=2, learn=False)
    conv = ex.learning_convergence(learned[0], off)
    lr = learned[0].report.analysis.learning
    red = reduce_to_2dof(params.drivetrain)
    acc = {n: 100.0 - abs(100.0 * (getattr(lr, n) / getattr(red, n) - 1.0)) for n in PARAMS}
    return {"fixed_rmse": fixed[1].rmse, "learned_rmse": learned[1].rmse, "true_rmse": reference[1].rmse,
            "fixed_valid": bool(np.all(fixed[1].report.window.valid)), "accuracy": acc,
            "values": {n: getattr(lr, n) for n in PARAMS}, "truth": {n: getattr(red, n) for n in PARAMS},
            "convergence": conv}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m tools.paper", description=__doc__.splitlines()[0])
    p.add_argument("--out", default="reports", help="output folder (default reports/)")
    p.add_argument("--seeds", type=int, default=20, help="noise seeds per drivetrain (default 20)")
    p.add_argument("--quick", action="store_true", help="3 drivetrains × 3 seeds (a smoke run)")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--no-figures", action="store_true")
    args = p.parse_args(argv)
    t0 = time.perf_counter()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    params = PlantParams()
    dts = ex.sweep_drivetrains()
    seeds = list(range(args.seeds))
    if args.quick:
        dts, seeds = [dts[0], params, dts[-1]], [0, 1, 2]
    print(f"running {len(dts)} drivetrains × {len(seeds)} seeds …", file=sys.stderr, flush=True)
    half = seeds[: max(1, len(seeds) // 2)]
    results = {
        "clean_100": sweep(dts, [0], 0.01, False, args.workers),
        "noisy_100": sweep(dts, seeds, 0.01, True, args.workers),
        "clean_50": sweep(dts, [0], 0.02, False, args.workers),
        "noisy_200": sweep(dts, half, 0.005, True, args.workers),
        # the causes: each half of the noise alone
        "disturbance_only_100": sweep(dts, half, 0.01, DISTURBANCE_ONLY, args.workers),
        "speed_noise_only_100": sweep(dts, half, 0.01, SPEED_NOISE_ONLY, args.workers),
    }
    default = {
        "observers_clean": ex.observer_rmse(params, ex.observer_model(params)),
        "observers_noisy": ex.observer_rmse(params, ex.observer_model(params), disturbances=replace(NOISE, seed=1)),
        "fig8": fixed_parameter_rmse(params),
        "learning": learning_experiment(params),
        "consistent": consistent_plants(params, seeds, args.workers),
    }
    default["vpo"], default["rate"] = vpo_and_rate_sweeps(params)
    from tools.paper.report import render, summary_rows

    figures = {} if args.no_figures else _figures(out, params, default)
    text = render(params, dts, seeds, results, default, figures, time.perf_counter() - t0)
    (out / "paper.md").write_text(text, encoding="utf-8")
    for row in summary_rows(results, default):
        print(" | ".join(str(c) for c in row))
    print(f"\nwrote {out / 'paper.md'} in {time.perf_counter() - t0:.0f} s", file=sys.stderr)
    return 0


def _figures(out: Path, params, default) -> dict:
    try:
        from tools.paper.figures import make_figures
    except ImportError:
        return {}
    try:
        return make_figures(out, params, default)
    except ImportError as exc:
        print(f"warning: no figures ({exc})", file=sys.stderr)
        return {}


if __name__ == "__main__":
    sys.exit(main())
