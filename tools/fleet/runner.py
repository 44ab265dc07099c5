"""A fleet run: hash the logs, take what the cache knows, analyse the rest in parallel, and
build the table's rows.

    hash (stat pre-check) → cache lookup → batches of the new content+options → rows

Identical files (the same content and options) are analysed once.  Results arrive in any
order; the rows are sorted at the end (tools.fleet.table), so the pool and Dask give the same
table.
"""
from __future__ import annotations

import dataclasses
import hashlib
import sys
import time
from pathlib import Path

from tools.fleet import table as table_module
from tools.fleet.cache import ResultCache, options_fingerprint
from tools.fleet.table import rows_of, sort_rows
from tools.fleet.version import tool_version


@dataclasses.dataclass
class FleetRun:
    """What a run did: its rows (the table's, sorted) and its counts and costs."""

    rows: list
    logs: int = 0
    analysed: int = 0            # tasks run (unique content+options not in the cache)
    cached: int = 0              # logs whose result came from the cache
    starts: int = 0
    errors: int = 0              # logs without a start (error or no complete start)
    aborted: int = 0
    wall_s: float = 0.0
    task_cpu_s: float = 0.0      # sum of the workers' CPU time over the tasks run
    parent_cpu_s: float = 0.0    # this process's CPU time (hashing, cache, rows; a LocalCluster's scheduler)
    worker_peak_rss_mb: dict = dataclasses.field(default_factory=dict)   # {pid: MB}
    version_mismatch: int = 0    # results from workers running other code (not cached)
    rows_digest: str | None = None   # what the rows are made of (cache keys, vehicles, sources, the
    # table code), where every result is one the cache keeps; None otherwise (see tools.fleet.cache)

    @property
    def vehicles(self) -> int:
        return len({r["vehicle"] for r in self.rows})


def run_fleet(entries, cache_path=None, engine: str = "pool", workers: int | None = None,
              dask_address: str = "local", executor=None, client=None, progress: bool = False,
              check=None, batch_size: int | None = None) -> FleetRun:
    """Analyse the entries (tools.fleet.discover.LogEntry) and return the run with its rows.

    engine: "pool" (ProcessPoolExecutor of ``workers``, or the given ``executor``) or "dask"
    (``dask_address``: "local" or tcp://HOST:PORT, or the given ``client``).  cache_path: the
    SQLite cache (None: none kept).  progress: a tqdm bar of files and starts on stderr.
    check: options (the command line's) checked before any task runs that uses them, so that
    a bad --dbc/--map/--params is one UsageError, not an error row per log.  batch_size: logs
    a task (default: tools.fleet.engines.batches sizes them from the logs and workers)."""
    from tools.fleet import engines
    t0, c0 = time.perf_counter(), time.process_time()
    version = tool_version()
    cache = ResultCache(cache_path)
    try:
        prints, keys, unreadable = {}, [], {}
        for e in entries:
            if e.options not in prints:
                prints[e.options] = options_fingerprint(e.options)
            try:
                keys.append(cache.key(cache.content_hash(e.path), prints[e.options], version))
            except OSError as exc:      # gone or unreadable since it was found: its row says so
                keys.append(f"unreadable:{e.path}")
                unreadable[keys[-1]] = {"starts": [], "tool_version": version,
                                        "error": f"{e.path}: cannot read: {exc.strerror or exc}"}
        results = {**cache.get_many(set(keys) - set(unreadable)), **unreadable}
        run = FleetRun(rows=[], logs=len(entries), cached=sum(k in results and k not in unreadable for k in keys))
        todo = {}
        for e, k in zip(entries, keys):
            if k not in results and k not in todo:
                todo[k] = (e.path, e.options)
        tasks, task_keys = list(todo.values()), list(todo)
        if check is not None and any(o == check for _, o in tasks):
            engines.check_options(check)
        per_key = {}
        for k in keys:
            per_key[k] = per_key.get(k, 0) + 1
        from tqdm import tqdm
        bar = tqdm(total=len(entries), initial=sum(per_key[k] for k in results if k in per_key), unit=" logs",
                   file=sys.stderr, disable=not progress, dynamic_ncols=True)
        starts_done = sum(len(r.get("starts", ())) * per_key[k] for k, r in results.items() if k in per_key)
        bar.set_postfix(starts=starts_done, refresh=False)
        stream = (engines.dask_results(tasks, dask_address, workers, client=client, batch_size=batch_size)
                  if engine == "dask" else
                  engines.pool_results(tasks, workers, executor=executor, batch_size=batch_size))
        try:
            for i, result in stream:
                k = task_keys[i]
                results[k] = result
                run.analysed += 1
                run.task_cpu_s += result.get("cpu_s", 0.0)
                if "pid" in result:
                    pid = result["pid"]
                    run.worker_peak_rss_mb[pid] = max(run.worker_peak_rss_mb.get(pid, 0.0), result["peak_rss_mb"])
                same_code = result.get("tool_version") == version
                run.version_mismatch += not same_code and "tool_version" in result
                if result.get("cacheable") and same_code:
                    cache.put(k, {n: v for n, v in result.items()
                                  if n not in ("pid", "cpu_s", "wall_s", "peak_rss_mb", "cacheable")})
                starts_done += len(result.get("starts", ())) * per_key[k]
                bar.update(per_key[k])
                bar.set_postfix(starts=starts_done, refresh=False)
        finally:
            bar.close()
            cache.commit()
        cacheable = not unreadable and all(results[k].get("cacheable", True) for k in task_keys) \
            and run.version_mismatch == 0
        if cacheable:
            h = hashlib.sha256(version.encode() + b"\0" + Path(table_module.__file__).read_bytes())
            for e, k in zip(entries, keys):
                h.update(f"\0{k}\t{e.vehicle}\t{e.source}".encode())
            run.rows_digest = h.hexdigest()
        rows = []
        for e, k in zip(entries, keys):
            r = results[k]
            rows += rows_of(r, e.vehicle, e.source)
            run.starts += len(r.get("starts", ()))
            run.errors += not r.get("starts")
            run.aborted += r.get("aborted", 0)
        run.rows = sort_rows(rows)
    finally:
        cache.close()
    run.wall_s, run.parent_cpu_s = time.perf_counter() - t0, time.process_time() - c0
    return run
