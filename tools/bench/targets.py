"""The budgets tools.bench judges its figures against (targets), apart from the runs so that
the judgement can be tested on made-up results."""
from __future__ import annotations


def get(d, *keys):
    for k in keys:
        if not isinstance(d, dict) or k not in d:
            return None
        d = d[k]
    return d


def targets(r: dict, cfg: dict) -> list[dict]:
    """[{target, figure, met}] for every budget of the issue (met None: not measured; with
    "na": the run was too small to judge it, the figure is kept)."""
    out = []
    quick = get(r, "meta", "mode") == "quick"

    def add(name, figure, ok, note="", small_run_judges=True):
        na = quick and not small_run_judges and figure is not None
        out.append({"target": name, "figure": figure, "met": None if figure is None or na else bool(ok),
                    **({"note": note} if note else {}), **({"na": "quick run"} if na else {})})

    for cyc, lim in (("10ms", 1.0), ("1ms", 2.0)):
        # repeated runs (--repeat): the worst run's p99 is judged; one run: its p99
        v = get(r, "ecu", "ticks_repeats", cyc, "process_cpu_ms_p99", "max")
        v = v if v is not None else get(r, "ecu", "ticks", cyc, "cpu_ms", "p99")
        # quick: one start, a few hundred ticks: the p99 is one of the worst few ticks
        add(f"ECU tick CPU p99 <= {lim:g} ms at {cyc} input (process CPU, worst of the runs)", v, v is not None and v <= lim,
            small_run_judges=False)
    # live, plant and ECU as two processes (issue 19): every run must meet it, so the worst of the
    # runs is judged; a quick run (one 5 s run, a few hundred ticks, one start) cannot judge a p99
    for cyc, lim in (("10ms", 0.5), ("1ms", 2.0)):
        v = get(r, "live", cyc, "spread", "tick_ms_p99", "max")
        add(f"live tick wall p99 <= {lim:g} ms at {cyc} input (worst of the runs)", v, v is not None and v <= lim,
            small_run_judges=False)
    v = get(r, "live", "1ms", "spread", "overruns", "max")
    runs = get(r, "live", "1ms", "runs") or []
    starts = sum(run.get("reports") or 0 for run in runs)
    add("live: 0 overruns over >= 10 starts at 1ms input", None if not runs else sum(run.get("overruns") or 0 for run in runs),
        v == 0 and starts >= 10, f"{starts} starts reported in {len(runs)} runs" if runs else "",
        small_run_judges=False)
    v = get(r, "live", "1ms", "spread", "analysis_ms_max", "max")
    add("live post-start analysis <= 10 ms at 1ms input (longest of all runs)", v, v is not None and v <= 10,
        small_run_judges=False)
    v = get(r, "ecu", "analysis", "p50")
    add("post-start analysis <= 20 ms (median of repeats; max in the table)", v, v is not None and v <= 20)
    v = get(r, "bus", "ecu_rss_mb")
    add("ECU RSS <= 150 MB (VmHWM of the live process)", v, v is not None and v <= 150)
    for name in ("EcuTorqueEstimate", "EcuStatus"):
        v = get(r, "bus", "timing", name, "jitter_ms", "p99")
        # quick: a 3 s run, ~150 periods: the p99 is one of the worst two
        add(f"{name} period jitter p99 <= 0.5 ms", v, v is not None and v <= 0.5, small_run_judges=False)
        d = get(r, "bus", "timing", name, "drift_ms_per_10min")
        e = get(r, "bus", "timing", name, "drift_2sigma_ms_per_10min")
        secs = get(r, "bus", "seconds")
        long_run = bool(secs and secs >= 600)      # a shorter run cannot bound 10 minutes' drift
        add(f"{name} no drift over 10 min (|drift| < 1 ms / 10 min, 2 sigma < 1 ms)", d if long_run else None,
            d is not None and e is not None and abs(d) < 1.0 and e < 1.0,
            f"+-{e} ms at 2 sigma" if long_run and e is not None else
            f"needs --long ({secs:g} s run: {d:+.2f} +-{e} ms/10 min extrapolated)" if secs and d is not None else "")
    # the frame count: every schedule slot has its frame, or the ECU says it skipped that tick
    # (an overrun it could not catch up with: the OS kept it off the CPU for over a tick)
    missing = get(r, "bus", "timing", "EcuTorqueEstimate", "missing")
    skipped = get(r, "bus", "ecu_stopped", "skipped_ticks")
    add("EcuTorqueEstimate frames = elapsed ticks - skipped ticks, within one frame", missing,
        missing is not None and skipped is not None and abs(missing - skipped) <= 1,
        f"{missing} missing, ECU skipped {skipped} ticks")
    v = get(r, "load", "ecu_max_ok_rate")
    # quick: 1 s per rate, the sender's achieved rate falls short of the 8,750 asked (8,716 seen)
    add("ECU keeps up with >= 8,750 frames/s (no overrun, no lost input)", v, v is not None and v >= 8750,
        small_run_judges=False)
    v = get(r, "flood", "overruns_not_starved")
    starts, reports, learned = (get(r, "flood", k) for k in ("plant_starts", "reports", "learned"))
    add("10k frames/s valid-CRC flood: 0 non-starved overruns, every start reported, none learned", v,
        v == 0 and starts is not None and reports == starts and learned == 0,
        "" if v is None else f"{reports} of {starts} starts reported, {learned} learned")
    sp = get(r, "decode", "speedup_cpu")
    n = get(r, "decode", "frames")
    add("tools.decode >= 10x the per-frame LogReader script (CPU time)", sp, sp is not None and sp >= 10,
        "" if n is None or n >= 2_000_000 else f"on {n:,} frames, not 2,000,000",
        small_run_judges=False)     # quick: 20,000 frames, the fixed costs (imports) dominate
    same = get(r, "decode", "identical_csv", "same")
    add("identical CSV values", same, same)
    full, quarter = get(r, "decode", "tools_decode", "max_rss_mb"), get(r, "decode", "tools_decode_quarter_log", "max_rss_mb")
    add("decode memory bounded (peak RSS full log <= 1.25 x quarter log + 10 MB)",
        full, full is not None and quarter is not None and full <= 1.25 * quarter + 10,
        small_run_judges=False)     # quick: a few MB of frames next to the interpreter's RSS
    # CPU, as the issue measured the JSON store's (32-47 ms): on the shared 2-core machines the
    # wall p99 also holds the times the OS ran another process (the table shows it, and FULL's)
    v = get(r, "store", "write_cpu_ms", "p99")
    rows = get(r, "store", "rows")
    wall = get(r, "store", "write_wall_ms", "p99")
    add("store write CPU p99 <= 2 ms at 100,000 history rows (as the ECU writes)", v,
        v is not None and v <= 2.0 and rows is not None and rows >= 100_000,
        f"wall p99 {wall} ms" if wall is not None else "",
        small_run_judges=False)     # quick: 200 writes, the p99 is the second worst
    v, n = get(r, "memory", "growth_mb"), get(r, "memory", "starts")
    # quick: 40 starts cannot show a growth of a few hundred bytes per start
    add("ECU peak RSS flat: after 1,000 starts within 2 MB of after 10", v, v is not None and v <= 2.0,
        "" if n is None or n >= 1000 else f"over {n:,} starts, not 1,000", small_run_judges=False)
    v = get(r, "plant", "x_realtime")
    add("plant >= 50x faster than real time", v, v is not None and v >= 50)
    # fleet (tools/bench/fleet.py); quick: a few logs, the pool's and cluster's fixed costs dominate
    v = get(r, "fleet", "throughput", "speedup")
    got = [get(r, "fleet", "throughput", n, "cores_obtained") for n in ("1", "2")]
    add("fleet: 2 workers >= 1.8x the throughput of 1", v, v is not None and v >= 1.8,
        f"the workers got {got[0]} / {got[1]} cores of the machine" if v is not None else "", small_run_judges=False)
    v = get(r, "fleet", "dask", "overhead_pct")
    add("fleet: Dask LocalCluster within 15 % of the process pool", v, v is not None and v <= 15,
        small_run_judges=False)
    v = get(r, "fleet", "rerun", "cli_rerun_pct")
    add("fleet: a re-run with nothing changed <= 5 % of the first run (CLI)", v, v is not None and v <= 5,
        small_run_judges=False)
    sizes = [s for s in get(r, "fleet", "sizes") or () if s.get("worker_cpu_ms_per_start")]
    per = [s["worker_cpu_ms_per_start"] + s["parent_cpu_ms_per_start"] for s in sizes]
    v = round(max(per) / min(per), 3) if per else None
    # CPU, not wall: on the shared machine the wall time holds what the other processes took
    add("fleet: CPU per start (workers + parent) flat over 10 / 100 / 1,000 logs (max / min <= 1.15)", v,
        v is not None and v <= 1.15, small_run_judges=False)
    v = sizes[-1]["worker_cpu_ms_per_start"] if sizes else None
    add("fleet worker CPU per start <= 15 ms (issue 18)", v, v is not None and v <= 15)
    v = get(r, "analysis", "cpu_ms_per_added_start")
    add("tools.analyze CPU per start <= 15 ms (beyond a 1-start log's run; issue 18)", v,
        v is not None and v <= 15, small_run_judges=False)     # quick: 2 starts, the fixed cost's noise
    return out


def target_status(t: dict) -> str:
    """MET, NOT MET, not measured, or n/a (quick run): the table's word for one target."""
    return f"n/a ({t['na']})" if t.get("na") else {True: "MET", False: "NOT MET", None: "not measured"}[t["met"]]
