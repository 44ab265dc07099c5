"""A synthetic durability fleet from our plant: vehicles, a log per vehicle per day, known truth.

    python -m tools.fleet.generate OUT_DIR [--vehicles 20] [--days 3] [--starts-per-day 20]
        [--seed 0] [--ageing K] [--steps 1] [--wear-pct -8] [--wear-per 100] [--step-pct -30]
        [--variation-pct 3] [--noise RPM] [--isg-disturbance NM] [--idle S] [--rest S] [--stop S]
        [--workers N] [-q]

Each vehicle's drivetrain is the nominal one with its damper stiffness (both stages) and the
inertias J1, J2, J3, J6 each scaled by 1 + N(0, variation)  (clipped to ±3 σ; deterministic per
seed).  K vehicles age (`--wear keq=P%/Nstarts`, P drawn in 0.75…1.25 × --wear-pct), --steps
vehicles lose --step-pct of Keq at a start drawn in the middle 30…70 % of their life, the others
stay as built.  Day d is one `python -m plant --log` run (--first-start (d−1)·S, speed noise and
ISG disturbance, its own seed), run in parallel: OUT_DIR/<vehicle>/dayNN.log with the plant's
per-start truth beside it (dayNN.log.truth.json).  OUT_DIR/truth.json holds, per vehicle: kind
(ageing | step | none), the wear/step options, step_at (start index), the drivetrain factors,
n_starts and, per quantity the plant knows (TRUTH_OF: natural frequency, Keq, damping ratio, and
the damper mode's damped frequency for reference), the true slope per 1000 starts (least squares
of the true per-start values on the start index, with a step term for a stepped vehicle) and the
step size.  The resonance's truth is not the plant's to know (``table_truth_slopes``): the
resonance is the CWT peak of the damper torque during a start, its truth the same CWT of the
plant's true torque, which the fleet table has per start (truth.resonance_frequency_hz).  That
peak depends on the crank angle a start begins at (the nominal drivetrain without noise: 14.3-15.3
Hz from 0 to 101°, 11.7-13.0 Hz from 112 to 169°, period 180°; a start begins where the last one
stopped, a log's first at the scenario's 0.3 rad), so it is bimodal, and its mean moves with
the wear at another rate than the mode (nominal drivetrain, 39 starts per Keq from 100 to 86 %:
0.49 Hz per Hz of the mode's damped frequency from 14.5 to 13.45 Hz).
Exit status 0; bad options: one ``error:`` line, exit 2.
"""
from __future__ import annotations

import argparse
import concurrent.futures
import contextlib
import json
import math
import os
import sys
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np

from dbc.cli import prog
from dbc.errors import UsageError

# quantity in the analysis rows → the plant truth that it estimates (plant.wear.start_truth); the
# damper mode's damped frequency as itself: it is not what the resonance estimates
TRUTH_OF = {"natural_frequency_hz": "natural_frequency_hz", "keq": "keq", "damping_ratio": "damping_ratio",
            "mode_damped_frequency_hz": "mode_damped_frequency_hz"}
# quantity → the fleet table's column of its per-start truth (tools.analyze's truth block)
TABLE_TRUTH_OF = {"resonance_frequency_hz": "truth.resonance_frequency_hz"}


class _Parser(argparse.ArgumentParser):
    def error(self, message):
        raise UsageError(message)


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog=prog("tools.fleet.generate"), description=__doc__.split("\n")[0])
    p.add_argument("out", metavar="OUT_DIR")
    p.add_argument("--vehicles", type=int, default=20)
    p.add_argument("--days", type=int, default=3, help="logs per vehicle (default %(default)s)")
    p.add_argument("--starts-per-day", type=int, default=20, help="(default %(default)s)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--ageing", type=int, default=None, metavar="K", help="ageing vehicles (default: a quarter)")
    p.add_argument("--steps", type=int, default=1, metavar="K", help="vehicles with a step (default 1)")
    p.add_argument("--wear-pct", type=float, default=-8.0, help="Keq change per --wear-per starts, %% (default -8)")
    p.add_argument("--wear-per", type=int, default=100, help="starts (default 100: fast to show in a test fleet)")
    p.add_argument("--step-pct", type=float, default=-30.0, help="Keq step, %% (default -30)")
    p.add_argument("--variation-pct", type=float, default=3.0, help="σ of the drivetrains' spread, %% (default 3)")
    p.add_argument("--noise", type=float, default=1.0, metavar="RPM", help="speed noise σ, rpm (default 1)")
    p.add_argument("--isg-disturbance", type=float, default=1.0, metavar="NM", help="σ, N·m (default 1)")
    p.add_argument("--idle", type=float, default=0.3, metavar="S", help="idle per start, s (default 0.3)")
    p.add_argument("--rest", type=float, default=None, metavar="S",
                   help="rest between starts, s (the scenario's rest_time_s; default the plant's)")
    p.add_argument("--stop", type=float, default=None, metavar="S",
                   help="the stop's ramp, s (the scenario's stop_time_s; default the plant's)")
    p.add_argument("--workers", type=int, default=None, help="processes (default: all cores)")
    p.add_argument("-q", "--quiet", action="store_true")
    p.add_argument("--debug", action="store_true")
    return p


def check(args) -> None:
    if not (1 <= args.vehicles <= 10_000 and 1 <= args.days <= 999 and 1 <= args.starts_per_day <= 100_000):
        raise UsageError("--vehicles 1…10000, --days 1…999, --starts-per-day 1…100000")
    ageing = args.vehicles // 4 if args.ageing is None else args.ageing
    if ageing < 0 or args.steps < 0 or ageing + args.steps > args.vehicles:
        raise UsageError(f"--ageing {ageing} + --steps {args.steps} must be ≥ 0 and at most --vehicles {args.vehicles}")
    if args.wear_per < 1 or not 0.0 <= args.variation_pct <= 20.0:
        raise UsageError("--wear-per must be ≥ 1 and --variation-pct 0…20")
    if args.workers is not None and args.workers < 1:
        raise UsageError("--workers must be ≥ 1")


def plan(args) -> dict:
    """Every vehicle's kind, drivetrain and plant options (pure; deterministic per --seed)."""
    from plant.params import PlantParams
    rng = np.random.default_rng(args.seed)
    ageing = args.vehicles // 4 if args.ageing is None else args.ageing
    kinds = ["ageing"] * ageing + ["step"] * args.steps + ["none"] * (args.vehicles - ageing - args.steps)
    kinds = [kinds[i] for i in rng.permutation(args.vehicles)]
    n_starts = args.days * args.starts_per_day
    nominal = PlantParams().drivetrain
    vehicles = {}
    for v, kind in enumerate(kinds):
        f = 1.0 + args.variation_pct / 100.0 * np.clip(rng.standard_normal(5), -3.0, 3.0)
        dt = replace(nominal, K23_stage1=nominal.K23_stage1 * f[0], K23_stage2=nominal.K23_stage2 * f[0],
                     J1=nominal.J1 * f[1], J2=nominal.J2 * f[2], J3=nominal.J3 * f[3], J6=nominal.J6 * f[4])
        rate = args.wear_pct * rng.uniform(0.75, 1.25)
        step_at = int(rng.integers(round(0.3 * n_starts), round(0.7 * n_starts) + 1))
        options = []
        if kind == "ageing":
            options = ["--wear", f"keq={rate:+.3f}%/{args.wear_per}starts"]
        elif kind == "step":
            options = ["--step", f"keq={args.step_pct:+g}%@{step_at}"]
        vehicles[f"veh{v + 1:03d}"] = {
            "kind": kind, "plant_options": options, "step_at": step_at if kind == "step" else None,
            "factors": {"K23": f[0], "J1": f[1], "J2": f[2], "J3": f[3], "J6": f[4]},
            "drivetrain": asdict(dt), "n_starts": n_starts}
    return vehicles


BLAS_THREAD_VARS = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")


def parallel_map(function, items: list, workers: int) -> list:
    """[function(item)] on a pool of fresh ("spawn") processes with numpy's BLAS pinned to one
    thread, as python -m plant and tools.analyze pin it (a forked worker would inherit the
    caller's BLAS thread pool); workers == 1: in this process."""
    import multiprocessing
    if workers == 1 or len(items) <= 1:
        return [function(item) for item in items]
    saved = {v: os.environ.get(v) for v in BLAS_THREAD_VARS}
    os.environ.update(dict.fromkeys(BLAS_THREAD_VARS, "1"))
    try:
        with concurrent.futures.ProcessPoolExecutor(
                min(workers, len(items)), mp_context=multiprocessing.get_context("spawn")) as pool:
            futures = [pool.submit(function, item) for item in items]     # every worker starts now
            for v, value in saved.items():
                if value is None:
                    os.environ.pop(v, None)
                else:
                    os.environ[v] = value
            return [f.result() for f in futures]
    finally:
        for v, value in saved.items():
            if value is None:
                os.environ.pop(v, None)
            else:
                os.environ[v] = value


def _run_plant(argv: list[str]) -> int:
    """One `python -m plant` run in this (worker) process, its JSON lines discarded."""
    from plant.__main__ import main as plant_main
    with open(os.devnull, "w") as null, contextlib.redirect_stdout(null):
        return plant_main(argv)


def true_slopes(starts: list[dict], step_at: int | None) -> tuple[dict, dict]:
    """Per quantity: the least-squares slope per 1000 starts of the true values on the start
    index n (y = a + b·n [+ c·(n ≥ step_at)]), and the step c (None without a step)."""
    n = np.array([s["start_index"] for s in starts], dtype=float)
    columns = [np.ones_like(n), n / 1000.0]
    if step_at is not None:
        columns.append((n >= step_at).astype(float))
    a = np.column_stack(columns)
    slopes, steps = {}, {}
    for quantity, key in TRUTH_OF.items():
        coef = np.linalg.lstsq(a, np.array([s[key] for s in starts]), rcond=None)[0]
        slopes[quantity] = float(coef[1])
        steps[quantity] = float(coef[2]) if step_at is not None else None
    return slopes, steps


def table_truth_slopes(rows: list[dict]) -> dict:
    """{vehicle: {quantity: true slope per 1000 starts}} of the TABLE_TRUTH_OF quantities, from the
    fleet table's rows: tools.fleet.trend's own fit (Theil–Sen; about the step it finds, within
    each segment) of the per-start truth column in place of the estimate.  That truth varies from
    start to start as the estimate does (the peak's two modes), so both are fitted alike: a least-
    squares slope of the same bimodal values differs from Theil–Sen's by 1.5 σ rms (60 vehicles)."""
    from tools.fleet import trend
    as_truth = [{**r, **{q: r.get(column, math.nan) for q, column in TABLE_TRUTH_OF.items()}} for r in rows]
    vehicles = trend.analyse(as_truth)["vehicles"]
    return {v: {q: e["slopes"][q]["per_1000_starts"] for q in TABLE_TRUTH_OF if q in e["slopes"]}
            for v, e in vehicles.items()}


def generate(args) -> dict:
    """Write the fleet and truth.json; returns the truth document."""
    from plant.params import Drivetrain
    from plant.wear import Wear, parse_rate, parse_step
    out = Path(args.out)
    vehicles = plan(args)
    from plant.params import params_from_dict
    params_from_dict({"scenario": {k: x for k, x in (("rest_time_s", args.rest), ("stop_time_s", args.stop))
                                   if x is not None}}, "--rest/--stop")
    for v in vehicles.values():         # every vehicle's life valid before any plant runs (ParamsError)
        opts = dict(zip(v["plant_options"][::2], v["plant_options"][1::2]))
        rates = (parse_rate(opts["--wear"]),) if "--wear" in opts else ()
        steps = (parse_step(opts["--step"]),) if "--step" in opts else ()
        Wear(rates, steps).check(Drivetrain(**v["drivetrain"]), v["n_starts"])
    jobs = []
    for vid, v in vehicles.items():
        folder = out / vid
        folder.mkdir(parents=True, exist_ok=True)
        params = folder / "plant-params.json"
        scenario = {k: x for k, x in (("rest_time_s", args.rest), ("stop_time_s", args.stop)) if x is not None}
        params.write_text(json.dumps({"drivetrain": v["drivetrain"], "scenario": scenario}), encoding="utf-8")
        number = int(vid[3:])
        for day in range(1, args.days + 1):
            jobs.append([
                "--log", str(folder / f"day{day:02d}.log"), "--params", str(params),
                "--starts", str(args.starts_per_day), "--idle", str(args.idle),
                "--first-start", str((day - 1) * args.starts_per_day),
                "--seed", str(args.seed * 1_000_003 + number * 1000 + day),
                "--speed-noise-rpm", str(args.noise), "--isg-disturbance-nm", str(args.isg_disturbance),
                *v["plant_options"]])
    codes = parallel_map(_run_plant, jobs, args.workers or os.cpu_count() or 1)
    failed = [job[1] for job, rc in zip(jobs, codes) if rc != 0]
    if failed:
        raise UsageError(f"the plant failed on {len(failed)} log(s), first {failed[0]}")
    for vid, v in vehicles.items():
        starts = []
        for day in range(1, args.days + 1):
            truth = json.loads((out / vid / f"day{day:02d}.log.truth.json").read_text(encoding="utf-8"))
            starts += truth["starts"]
        v["slopes_per_1000_starts"], v["step_size"] = true_slopes(starts, v["step_at"])
    document = {"seed": args.seed, "days": args.days, "starts_per_day": args.starts_per_day,
                "quantities": TRUTH_OF, "table_quantities": TABLE_TRUTH_OF, "vehicles": vehicles}
    (out / "truth.json").write_text(json.dumps(document, indent=1), encoding="utf-8")
    return document


def run(args) -> int:
    check(args)
    document = generate(args)
    if not args.quiet:
        kinds = [v["kind"] for v in document["vehicles"].values()]
        print(f"{args.out}: {len(kinds)} vehicles ({kinds.count('ageing')} ageing, {kinds.count('step')} step), "
              f"{args.days} logs × {args.starts_per_day} starts each", file=sys.stderr)
    return 0


def main(argv=None) -> int:
    from plant.params import ParamsError
    from tools.cli import run_main
    try:
        args = build_parser().parse_args(argv)
    except UsageError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    return run_main(run, args, (UsageError, ParamsError, OSError))


if __name__ == "__main__":
    sys.exit(main())
