"""The fleet section of tools.bench: python -m tools.fleet's throughput, scaling and cache.

The fleet: ``base`` logs written by ``python -m plant --log`` (``starts`` starts each, seeds
1…base, speed noise on), copied to ``max(sizes)`` logs of 20 per vehicle, copy k with its
timestamps moved by k days, so that every file has its own content (the cache and the
identical-file rule see different logs) and is analysed in full.

Measured, side by side in one run (warm pools: the start-up of a pool or a cluster is its own
figure; the machine is shared, so compare within the run):

* throughput (starts/s) on 1 and 2 pool workers over the same ``throughput_logs`` logs, the
  speed-up and the efficiency (speed-up / workers);
* the cost per start (wall, and the workers' CPU) at each of ``sizes`` logs on 2 workers, the
  run of the least worker CPU of ``repeats``;
* every worker's peak RSS (VmHWM) after the smallest and after the largest run;
* the Dask LocalCluster (2 processes, 1 thread each) against the pool on the same logs, in
  the same batches (tools.fleet.engines.batches), at least DASK_REPEATS runs each: wall min
  and median, and the CPU each run cost the machine;
* a re-run with nothing changed against the first run, both with the cache: in-process
  (run_fleet + the table), and the CLI as a user runs it (a fresh interpreter: imports,
  hashing pre-check, cache reads; the table left as the CLI's previous run wrote it);
* what 100,000 starts need on N workers, from these figures.

"Cores obtained" is the workers' CPU seconds per wall second: on a shared machine (and with
Linux's sched_autogroup, where one session's processes share that session's fair share) more
workers get no more CPU than the machine gives, so the speed-up is read beside it.
"""
from __future__ import annotations

import math
import os
import re
import shutil
import statistics
import time
from pathlib import Path

from tools.bench.offline import PY, run_child

_STAMP = re.compile(rb"^\((\d+)\.(\d+)\)", re.M)
DAY_S = 86400
LOGS_PER_VEHICLE = 20
DASK_REPEATS = 8              # runs of each engine in the Dask comparison (at least)


def _shifted(text: bytes, offset_s: int) -> bytes:
    """Candump -L text with every timestamp moved by offset_s (whole seconds: exact)."""
    return _STAMP.sub(lambda m: b"(%d.%s)" % (int(m.group(1)) + offset_s, m.group(2)), text)


def make_fleet(tmp: Path, n_logs: int, base: int, starts: int) -> tuple[Path, dict]:
    """tmp/fleet/veh_NNN/dayNNN.log (see the module docstring); (root, timings)."""
    tmp.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    bases, gen = [], []
    for seed in range(1, base + 1):
        path = tmp / f"base{seed}.log"
        gen.append(run_child([PY, "-m", "plant", "--log", str(path), "--starts", str(starts), "--seed", str(seed),
                              "--speed-noise-rpm", "0.5"]))
        bases.append(path.read_bytes())
    t1 = time.perf_counter()
    root = tmp / "fleet"
    if root.exists():
        shutil.rmtree(root)
    for k in range(n_logs):
        folder = root / f"veh_{k // LOGS_PER_VEHICLE:03d}"
        folder.mkdir(parents=True, exist_ok=True)
        (folder / f"day{k % LOGS_PER_VEHICLE:03d}.log").write_bytes(_shifted(bases[k % base], k * DAY_S))
    return root, {"plant_s": round(t1 - t0, 2), "plant_s_per_start": round(sum(g["wall_s"] for g in gen)
                                                                           / (base * starts), 3),
                  "copy_s": round(time.perf_counter() - t1, 2), "log_kb": round(len(bases[0]) / 1024, 1)}


def _warm_pool(workers: int, log: Path):
    """A pool of ``workers`` processes, each having analysed ``log`` once; (executor, start-up s)."""
    from tools.fleet.engines import pool, warm_up
    t0 = time.perf_counter()
    ex = pool(workers)
    pids = {f.result() for f in [ex.submit(warm_up, 0.5, str(log)) for _ in range(workers)]}
    return ex, round(time.perf_counter() - t0, 2), len(pids)


def _measure(fleet_run, label: str) -> dict:
    starts = fleet_run.starts
    rss = fleet_run.worker_peak_rss_mb
    return {"label": label, "logs": fleet_run.logs, "starts": starts, "analysed": fleet_run.analysed,
            "wall_s": round(fleet_run.wall_s, 3),
            "starts_per_s": round(starts / fleet_run.wall_s, 2) if fleet_run.wall_s else None,
            "wall_ms_per_start": round(1e3 * fleet_run.wall_s / starts, 2) if starts else None,
            "worker_cpu_ms_per_start": round(1e3 * fleet_run.task_cpu_s / starts, 2) if starts else None,
            "parent_cpu_ms_per_start": round(1e3 * fleet_run.parent_cpu_s / starts, 2) if starts else None,
            "cores_obtained": round(fleet_run.task_cpu_s / fleet_run.wall_s, 2) if fleet_run.wall_s else None,
            "worker_peak_rss_mb": sorted(rss.values()), "errors": fleet_run.errors}


def fleet_scaling(tmp: Path, sizes=(10, 100, 1000), throughput_logs: int = 100, base: int = 8,
                  starts: int = 2, repeats: int = 2) -> dict:
    """All the figures of the module docstring, as a dict."""
    from tools.fleet import discover
    from tools.fleet.runner import run_fleet
    from tools.fleet.table import write_table
    root, gen = make_fleet(tmp, max(sizes), base, starts)
    entries = discover.discover(root, discover.AnalysisOptions())
    out = {"fleet": {"logs": len(entries), "starts_per_log": starts, "base_logs": base, **gen}}

    warm = tmp / "base1.log"
    ex1, up1, _ = _warm_pool(1, warm)
    ex2, up2, _ = _warm_pool(2, warm)
    try:
        # 1 and 2 workers alternately, the best of `repeats` each: the other processes on a
        # shared machine only ever slow a run down
        runs = {1: [], 2: []}
        for _ in range(repeats):
            for n, ex in ((1, ex1), (2, ex2)):
                runs[n].append(_measure(run_fleet(entries[:throughput_logs], None, executor=ex), f"{n} worker(s)"))
        one, two = (max(runs[n], key=lambda m: m["starts_per_s"]) for n in (1, 2))
        out["startup_s"] = {"pool_1_worker": up1, "pool_2_workers": up2}
        out["throughput"] = {"1": one, "2": two, "repeats": repeats,
                             "speedup": round(two["starts_per_s"] / one["starts_per_s"], 3),
                             "efficiency": round(two["starts_per_s"] / one["starts_per_s"] / 2, 3)}
        per_size, cache = [], tmp / "bench.cache.sqlite"
        for n in sizes:
            # the least worker CPU of `repeats` runs (the other processes of a shared machine only
            # add to it: one 1,000-log run varied by 10 %); the largest's first run with the cache,
            # as the re-run's first run, the others without (they would read the cache)
            tries = [_measure(run_fleet(entries[:n], cache if n == max(sizes) and k == 0 else None, executor=ex2),
                              f"{n} logs") for k in range(repeats)]
            best = min(tries, key=lambda m: m["worker_cpu_ms_per_start"] or math.inf)
            per_size.append({**best, "first_run_wall_s": tries[0]["wall_s"],
                             "worker_cpu_ms_per_start_runs": [m["worker_cpu_ms_per_start"] for m in tries]})
        out["sizes"] = per_size
        ex1.shutdown()
        out["dask"] = _dask_vs_pool(entries[:throughput_logs], ex2, warm, max(DASK_REPEATS, repeats))
    finally:
        ex1.shutdown()
        ex2.shutdown()
    # re-run with nothing changed: in-process, then the CLI in a fresh interpreter
    table = tmp / "fleet.parquet"
    t0 = time.perf_counter()
    write_table(run_fleet(entries, cache).rows, table)
    rerun_s = time.perf_counter() - t0
    first_s = per_size[-1]["first_run_wall_s"]          # (the run that filled the cache)
    # the CLI twice: the first writes the table and notes it in the cache (as a user's first CLI
    # run would have), the second is the re-run measured
    run_child([PY, "-m", "tools.fleet", str(root), "--out", str(table), "--cache", str(cache), "-q"])
    cli = run_child([PY, "-m", "tools.fleet", str(root), "--out", str(table), "--cache", str(cache), "-q"])
    cli_first_s = first_s + up2          # a CLI first run pays the pool's start-up too
    out["rerun"] = {"logs": len(entries), "first_s": first_s, "rerun_in_process_s": round(rerun_s, 3),
                    "rerun_in_process_pct": round(100 * rerun_s / first_s, 2),
                    "cli_rerun_s": cli["wall_s"], "cli_rc": cli["rc"], "cli_first_s": round(cli_first_s, 2),
                    "cli_rerun_pct": round(100 * cli["wall_s"] / cli_first_s, 2),
                    "cache_kb_per_start": round(cache.stat().st_size / 1024 / max(1, per_size[-1]["starts"]), 2),
                    "table_kb_per_start": round(table.stat().st_size / 1024 / max(1, per_size[-1]["starts"]), 3)}
    out["peak_rss_mb"] = {"after_smallest": max(per_size[0]["worker_peak_rss_mb"], default=None),
                          "after_largest": max(per_size[-1]["worker_peak_rss_mb"], default=None)}
    out["projection"] = projection(out)
    return out


def _processes_cpu_s(pids) -> float:
    """The CPU seconds the processes ``pids`` have used so far (psutil: dask.distributed needs it)."""
    import psutil
    total = 0.0
    for pid in pids:
        t = psutil.Process(pid).cpu_times()
        total += t.user + t.system
    return total


def _spread(values: list) -> dict:
    return {"min": round(min(values), 3), "median": round(statistics.median(values), 3),
            "all": [round(v, 3) for v in values]}


def _dask_vs_pool(entries, executor, warm: Path, repeats: int) -> dict:
    """The same logs on a warm LocalCluster (2 processes) and on the warm 2-worker pool,
    ``repeats`` runs each in the order pool, Dask, Dask, pool, … (a drift of the machine's load
    falls on both).  Wall: the min and the median of each; ``overhead_pct`` from the mins (the
    other processes on a shared machine only ever slow a run down), ``overhead_pct_median``
    from the medians, ``overhead_pct_pairs`` the median over the runs next to each other (the
    k-th of each: they share the machine's load of the moment).  CPU: the parent's (with a
    LocalCluster, its scheduler's) and the engine's worker processes', the median of each
    engine, and ``cpu_overhead_pct``: what a Dask run costs the machine beyond a pool run,
    which the other processes sway less than the wall time."""
    try:
        import distributed
    except ImportError:
        return {"skipped": "dask.distributed not installed (pip install -e '.[fleet]')"}
    from tools.fleet.engines import BATCHES_PER_WORKER, local_cluster, warm_up
    from tools.fleet.runner import run_fleet
    t0 = time.perf_counter()
    load = [round(os.getloadavg()[0], 2)]
    with local_cluster(2) as cluster, distributed.Client(cluster) as client:
        client.run(warm_up, 0.0, str(warm))
        up = round(time.perf_counter() - t0, 2)
        pids = {"pool": list(executor._processes), "dask": list(client.run(os.getpid).values())}
        runs, cpu = {"pool": [], "dask": []}, {"pool": [], "dask": []}
        for k in range(repeats):
            for engine in (("pool", "dask") if k % 2 == 0 else ("dask", "pool")):
                w0 = _processes_cpu_s(pids[engine])
                if engine == "pool":
                    fr = run_fleet(entries, None, executor=executor)
                    runs["pool"].append(_measure(fr, "pool, 2 workers"))
                else:
                    fr = run_fleet(entries, None, "dask", client=client)
                    runs["dask"].append(_measure(fr, "Dask LocalCluster, 2 processes"))
                cpu[engine].append(fr.parent_cpu_s + _processes_cpu_s(pids[engine]) - w0)
    load.append(round(os.getloadavg()[0], 2))
    pool, dask = (min(runs[k], key=lambda m: m["wall_s"]) for k in ("pool", "dask"))
    wall = {k: _spread([m["wall_s"] for m in runs[k]]) for k in runs}
    cpu_s = {k: _spread(cpu[k]) for k in cpu}
    pct = lambda a, b: round(100 * (a / b - 1), 1)
    return {"startup_s": up, "run": dask, "pool": pool, "repeats": repeats, "order": "pool, Dask, Dask, pool, ...",
            "tasks_per_worker": BATCHES_PER_WORKER, "load_avg_1min": load,
            "wall_s": wall, "cpu_s": cpu_s,
            "overhead_pct": pct(wall["dask"]["min"], wall["pool"]["min"]),
            "overhead_pct_median": pct(wall["dask"]["median"], wall["pool"]["median"]),
            "overhead_pct_pairs": round(statistics.median(100 * (d / p - 1) for d, p in
                                                          zip(wall["dask"]["all"], wall["pool"]["all"])), 1),
            "cpu_overhead_pct": pct(cpu_s["dask"]["median"], cpu_s["pool"]["median"])}


def projection(r: dict, starts: int = 100_000, workers=(1, 2, 16, 64)) -> dict:
    """What ``starts`` starts need on N workers.  On N free cores the run is CPU-bound:
    time = starts x max(worker CPU per start / N, parent CPU per start) (the parent's share is
    serial: hashing, cache, rows); the rates measured here on 1 and 2 workers are given beside
    (on a shared machine they hold what the OS gave the workers)."""
    sizes, t = r.get("sizes") or [], r.get("throughput") or {}
    if not sizes or not sizes[-1].get("worker_cpu_ms_per_start"):
        return {}
    w, p = sizes[-1]["worker_cpu_ms_per_start"] / 1e3, sizes[-1]["parent_cpu_ms_per_start"] / 1e3
    free = {str(n): round(starts * max(w / n, p) / 3600, 3) for n in workers}
    measured = {n: round(starts / (t[n]["starts_per_s"]) / 3600, 3) for n in ("1", "2") if n in t}
    rr, per_log = r.get("rerun") or {}, (r.get("fleet") or {}).get("starts_per_log") or 1
    # a re-run: the CLI's fixed cost (interpreter, imports) + the in-process cost per log
    rerun_s = (rr["cli_rerun_s"] - rr["rerun_in_process_s"] + rr["rerun_in_process_s"] / rr["logs"]
               * starts / per_log) if rr else None
    return {"starts": starts, "hours_on_free_cores": free, "hours_at_measured_rate": measured,
            "parent_limit_workers": round(w / p) if p else None,
            "worker_rss_mb": (r.get("peak_rss_mb") or {}).get("after_largest"),
            "cache_mb": round(starts * rr.get("cache_kb_per_start", 0) / 1024, 1),
            "table_mb": round(starts * rr.get("table_kb_per_start", 0) / 1024, 1),
            "rerun_s": None if rerun_s is None else round(rerun_s, 1)}


def _hours(h: float) -> str:
    return f"{h:.2f} h" if h >= 1 else f"{60 * h:.1f} min"


def table_rows(f: dict) -> list[tuple]:
    """The bench table's rows of the fleet section."""
    if "throughput" not in f:
        return []
    rows, t = [], f["throughput"]
    fl = f["fleet"]
    rows.append(("fleet", "fleet (python -m plant --log, copies shifted by days)",
                 f"{fl['logs']:,} logs x {fl['starts_per_log']} starts ({fl['log_kb']} KB a log) from "
                 f"{fl['base_logs']} plant logs; pool start-up 1 / 2 workers {f['startup_s']['pool_1_worker']} / "
                 f"{f['startup_s']['pool_2_workers']} s"))
    rows.append(("fleet", f"throughput 1 / 2 workers ({t['1']['logs']} logs, {t['1']['starts']} starts)",
                 f"{t['1']['starts_per_s']} / {t['2']['starts_per_s']} starts/s: {t['speedup']}x, "
                 f"efficiency {t['efficiency']} (best of {t['repeats']}, alternately; the workers got "
                 f"{t['1']['cores_obtained']} / {t['2']['cores_obtained']} cores, CPU per start "
                 f"{t['1']['worker_cpu_ms_per_start']} / {t['2']['worker_cpu_ms_per_start']} ms)"))
    for s in f["sizes"]:
        rows.append(("fleet", f"{s['logs']:,} logs ({s['starts']:,} starts), 2 workers: per start wall / worker CPU / "
                              "parent CPU",
                     f"{s['wall_ms_per_start']} / {s['worker_cpu_ms_per_start']} / {s['parent_cpu_ms_per_start']} ms "
                     f"({s['wall_s']} s, the workers got {s['cores_obtained']} cores)"))
    p = f["peak_rss_mb"]
    rows.append(("fleet", "worker peak RSS after the smallest / largest run", f"{p['after_smallest']} / "
                                                                              f"{p['after_largest']} MB"))
    d = f.get("dask") or {}
    if "skipped" in d:
        rows.append(("fleet", "Dask LocalCluster", "not measured: " + d["skipped"]))
    elif d:
        wall, cpu = d.get("wall_s"), d.get("cpu_s")
        spread = (f"; median {wall['dask']['median']} s vs {wall['pool']['median']} s "
                  f"({d['overhead_pct_median']:+} %, adjacent runs {d['overhead_pct_pairs']:+} %), "
                  f"CPU median {cpu['dask']['median']} s vs {cpu['pool']['median']} s ({d['cpu_overhead_pct']:+} %)"
                  if wall and cpu else "")
        rows.append(("fleet", f"Dask LocalCluster (2 processes) vs pool (2 workers), {d['run']['logs']} logs: wall",
                     f"{d['run']['wall_s']} s vs {d['pool']['wall_s']} s ({d['overhead_pct']:+} %, best of "
                     f"{d['repeats']}, alternately{spread}; cores got {d['run']['cores_obtained']} vs "
                     f"{d['pool']['cores_obtained']}); CPU per start worker / parent "
                     f"{d['run']['worker_cpu_ms_per_start']} / "
                     f"{d['run']['parent_cpu_ms_per_start']} vs {d['pool']['worker_cpu_ms_per_start']} / "
                     f"{d['pool']['parent_cpu_ms_per_start']} ms; cluster start-up {d['startup_s']} s"))
    rr = f["rerun"]
    rows.append(("fleet", f"re-run, nothing changed ({rr['logs']:,} logs): CLI / in-process vs first run",
                 f"{rr['cli_rerun_s']} s of {rr['cli_first_s']} s ({rr['cli_rerun_pct']} %) / "
                 f"{rr['rerun_in_process_s']} s of {rr['first_s']} s ({rr['rerun_in_process_pct']} %)"))
    pr = f.get("projection") or {}
    if pr:
        free = ", ".join(f"{n}: {_hours(h)}" for n, h in pr["hours_on_free_cores"].items())
        meas = ", ".join(f"{n}: {_hours(h)}" for n, h in pr["hours_at_measured_rate"].items())
        rows.append(("fleet", f"{pr['starts']:,} starts on N free cores (worker CPU / N, the parent's serial "
                              "share as the floor)",
                     f"{free} (the parent's share limits it at ~{pr['parent_limit_workers']} workers); at this "
                     f"run's measured rate on 1 / 2 workers: {meas}"))
        rows.append(("fleet", f"{pr['starts']:,} starts: memory, files, a re-run",
                     f"{pr['worker_rss_mb']} MB RAM a worker; cache {pr['cache_mb']} MB, table {pr['table_mb']} MB; "
                     f"a re-run with nothing changed ~{pr['rerun_s']} s"))
    return rows
