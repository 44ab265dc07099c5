"""Batches of logs, run on a local process pool or on a Dask cluster.

``analyse_log(path, options)`` analyses one log: ``tools.analyze.analyze_logs([path], …)`` in
the worker, returned as a plain dict (JSON-ready).  It never raises: a log that cannot be
analysed (LogError, UsageError: a corrupt log, a bad DBC) is a result with ``error`` set and
``cacheable`` True (the same file gives the same error); anything else is an error that is
not cached, so that the next run tries again.

A task is ``analyse_batch``: a few consecutive logs, each analysed and caught on its own by
analyse_log (``batches``: about BATCHES_PER_WORKER tasks a worker).  A log takes ~40-80 ms,
which is small for Dask (it costs ~2-4 ms of scheduler and worker CPU a task, and its
workers' event loops run beside the task on the same cores), so fewer, larger tasks keep its
overhead small; the pool runs the same batches.

``pool_results(tasks, workers)`` and ``dask_results(tasks, address, workers)`` yield
``(index, result)`` per log as batches finish, in any order.  The pool is concurrent.futures'
ProcessPoolExecutor (forkserver on Linux, spawn elsewhere) whose workers pin numpy's BLAS to
one thread before numpy loads; Dask's nanny pins the same variables itself
(``distributed.nanny.pre-spawn-environ``).  A batch that fails (its worker died) is retried log
by log, so that only the log that kills its worker is an error row, never the batch or the
run's end.  Nothing here schedules: the executors do.

This module imports neither numpy nor the analysis at import time, so that a spawned worker
unpickling ``analyse_batch`` can still pin the BLAS threads.
"""
from __future__ import annotations

import os
import sys
import time

BLAS_THREAD_VARS = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")
BATCHES_PER_WORKER = 4        # tasks a worker: few (Dask's cost per task), enough to even out the end
# A LocalCluster for one fleet run, tuned for it (measured on 2 cores, tools.bench --only fleet):
# * no dashboard, so no profile page: its workers need not sample their stacks every 10 ms;
# * its scheduler and workers need not check every 20 ms that their event loop is not blocked
#   (a late check only logs a warning): idle, the two cost ~60 ms of CPU a second in the
#   scheduler and ~40 ms in each worker, on the cores the analysis runs on (after: 19, 9-10);
# * glibc keeps its default malloc trimming: Dask sets MALLOC_TRIM_THRESHOLD_=65536 in its
#   workers to hand freed memory back at once, which turns each large numpy array into an
#   mmap and its page faults (~600 more a log) and costs the analysis 4-15 % of its CPU; a
#   worker's memory here is flat (one log at a time, freed after it).
LOCAL_CLUSTER_CONFIG = {"distributed.worker.profile.enabled": False, "distributed.admin.tick.interval": "1s",
                        "distributed.nanny.pre-spawn-environ.MALLOC_TRIM_THRESHOLD_": None}
_DB_CACHE: dict = {}          # per worker process: (path, size, mtime_ns) → cantools Database


def pin_blas_threads() -> None:
    """Pool initializer: one BLAS thread (the matrices are tiny; see tools/__init__.py)."""
    for var in BLAS_THREAD_VARS:
        os.environ.setdefault(var, "1")


def _database(path: str | None):
    """The worker's loaded DBC (loaded once per process and file version)."""
    if path is None:
        return None
    st = os.stat(path)
    key = (path, st.st_size, st.st_mtime_ns)
    if key not in _DB_CACHE:
        from tools.analyze import load_db
        _DB_CACHE.clear()  # one fleet run rarely mixes more than a few DBCs; keep the last one
        _DB_CACHE[key] = load_db(path)
    return _DB_CACHE[key]


def _peak_rss_mb() -> float:
    import resource
    kb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return round(kb / (1024.0 * 1024.0) if sys.platform == "darwin" else kb / 1024.0, 1)


def analyse_log(path: str, options) -> dict:
    """Analyse one log as ``python -m tools.analyze PATH`` would (with ``options``, a
    tools.fleet.discover.AnalysisOptions): {starts: [the --json start entries], aborted,
    warnings, why_no_start, error, cacheable, tool_version, pid, cpu_s, wall_s, peak_rss_mb}."""
    pin_blas_threads()
    t0, c0 = time.perf_counter(), time.process_time()
    from tools.fleet.version import tool_version
    out = {"starts": [], "aborted": 0, "warnings": [], "why_no_start": None, "error": None, "cacheable": True}
    try:
        from dbc.errors import UsageError
        from tools.analyze import analyze_logs
        from tools.logio.base import LogError
        try:
            res = analyze_logs([path], _database(options.dbc), params=options.params, **options.kwargs())
            res.check_input()
            out.update(starts=[s.to_dict() for s in res.starts], aborted=len(res.aborted),
                       warnings=list(res.warnings), why_no_start=res.why_no_start)
        except (LogError, UsageError, OSError) as exc:
            out["error"] = " ".join(str(exc).split())
    except Exception as exc:  # noqa: BLE001 - a task's failure is its log's row, never the run's end
        out.update(error=f"unexpected {type(exc).__name__}: {' '.join(str(exc).split())}", cacheable=False)
    out.update(tool_version=tool_version(), pid=os.getpid(), cpu_s=time.process_time() - c0,
               wall_s=time.perf_counter() - t0, peak_rss_mb=_peak_rss_mb())
    return out


def analyse_batch(tasks: list) -> list[dict]:
    """analyse_log for each (path, options) of ``tasks``, in order: one log's failure is that
    log's result, never the batch's."""
    return [analyse_log(path, options) for path, options in tasks]


def batches(n_tasks: int, workers: int, size: int | None = None) -> list[list[int]]:
    """The task indices 0…n_tasks-1 in consecutive batches: of ``size``, or by default
    BATCHES_PER_WORKER a worker (at most one a task) whose sizes differ by one at most, so
    that the workers finish together."""
    if size is not None:
        bounds = list(range(0, n_tasks, max(1, size))) + [n_tasks]
    else:
        count = min(n_tasks, BATCHES_PER_WORKER * max(1, workers))
        bounds = [k * n_tasks // count for k in range(count + 1)] if count else [0]
    return [list(range(a, b)) for a, b in zip(bounds, bounds[1:])]


def check_options(options) -> None:
    """UsageError when the options cannot analyse any log (bad DBC, mapping, params, numbers):
    analyze_logs on no log checks them all."""
    from tools.analyze import analyze_logs
    analyze_logs([], _database(options.dbc), params=options.params, **options.kwargs())


def warm_up(hold_s: float = 0.0, log: str | None = None) -> int:
    """Import the analysis and analyse ``log`` once (a worker's fixed costs: imports, the
    DBC, first-call caches); return the worker's pid.  hold_s keeps the worker busy so that a
    pool's next warm-up task goes to another worker."""
    pin_blas_threads()
    import tools.analyze  # noqa: F401
    if log is not None:
        from tools.fleet.discover import AnalysisOptions
        analyse_log(log, AnalysisOptions())
    time.sleep(hold_s)
    return os.getpid()


def pool(workers: int | None = None):
    """A ProcessPoolExecutor of ``workers`` processes (default: every core), BLAS pinned."""
    from concurrent.futures import ProcessPoolExecutor
    return ProcessPoolExecutor(max(1, workers or os.cpu_count() or 1), mp_context=_context(),
                               initializer=pin_blas_threads)


def died(exc: BaseException) -> dict:
    """The result of a task whose worker failed (killed, out of memory, not importable)."""
    return {"starts": [], "aborted": 0, "warnings": [], "why_no_start": None, "cacheable": False,
            "error": f"worker failed: {type(exc).__name__}: {' '.join(str(exc).split())}"[:2000]}


def _context():
    import multiprocessing
    return multiprocessing.get_context("forkserver" if sys.platform.startswith("linux") else "spawn")


class _PoolRounds:
    """Rounds of batches on a process pool: the given ``executor``, or an own one of
    ``workers`` processes, replaced by a fresh one once a worker's death has broken it."""

    def __init__(self, executor, workers: int):
        self.workers, self.own = workers, []
        self.executor = executor or self._fresh()

    def _fresh(self):
        self.own.append(pool(self.workers))
        return self.own[-1]

    def _submit(self, batch_tasks: list):
        from concurrent.futures.process import BrokenProcessPool
        try:
            return self.executor.submit(analyse_batch, batch_tasks)
        except BrokenProcessPool:
            self.executor = self._fresh()
            return self.executor.submit(analyse_batch, batch_tasks)

    def run(self, tasks: list, batch_list: list, in_flight: int | None = None):
        """Yield (index, result) of the batches' logs as batches finish, with at most
        ``in_flight`` batches submitted at a time (None: all at once); return [(index,
        exception)] for the logs of the batches that failed."""
        from concurrent.futures import FIRST_COMPLETED, wait
        todo, running, failed = list(reversed(batch_list)), {}, []
        while todo or running:
            while todo and (in_flight is None or len(running) < in_flight):
                batch = todo.pop()
                running[self._submit([tasks[i] for i in batch])] = batch
            done, _ = wait(running, return_when=FIRST_COMPLETED)
            for fut in done:
                batch = running.pop(fut)
                try:
                    yield from zip(batch, fut.result())
                except Exception as exc:  # noqa: BLE001 - BrokenProcessPool & co: retried or that log's row
                    failed += [(i, exc) for i in batch]
        return failed

    def close(self) -> None:
        for executor in self.own:
            executor.shutdown(wait=True, cancel_futures=True)


def pool_results(tasks: list, workers: int | None = None, executor=None, batch_size: int | None = None):
    """Yield (index, result) for tasks [(path, options)] on a process pool of ``workers``
    (default: every local core), or on a given ``executor``, in ``batches``.  A worker that
    dies breaks a ProcessPoolExecutor and fails every batch in it: the failed batches' logs
    run again on a fresh pool, one a task and as many at a time as workers, then those that
    failed again alone, so that only the log that fails alone is its error row."""
    if not tasks:
        return
    tasks = [(str(p), o) for p, o in tasks]
    workers = max(1, workers or os.cpu_count() or 1)
    rounds = _PoolRounds(executor, min(workers, len(tasks)))
    try:
        failed = yield from rounds.run(tasks, batches(len(tasks), workers, batch_size))
        for in_flight in (workers, 1):
            if failed:
                failed = yield from rounds.run(tasks, [[i] for i, _ in failed], in_flight)
        for i, exc in failed:
            yield i, died(exc)
    finally:
        rounds.close()


def require_dask():
    """dask.distributed, or a UsageError naming the extra to install."""
    try:
        import distributed
    except ImportError:
        from dbc.errors import UsageError
        raise UsageError("--dask needs dask.distributed: pip install -e '.[fleet]' "
                         "(or pip install 'dask[distributed]')") from None
    return distributed


def local_cluster(workers: int | None = None):
    """A dask.distributed LocalCluster of worker processes, one thread each, without what only
    a dashboard shows (LOCAL_CLUSTER_CONFIG).  Its processes log only what is CRITICAL: when the
    cluster closes, a worker's heartbeat can still reach for the scheduler that went first and log
    "Failed to communicate with scheduler during heartbeat" with its traceback at ERROR (a race
    in distributed's shutdown, seen once in tools.bench --quick), while what a run must know comes
    back through the client anyway (a task's failure is its log's error row, a dead worker's batch
    runs again)."""
    import logging
    distributed = require_dask()
    import dask
    with dask.config.set(LOCAL_CLUSTER_CONFIG):   # the nannies pass it on to their workers
        return distributed.LocalCluster(n_workers=max(1, workers or os.cpu_count() or 1), threads_per_worker=1,
                                        processes=True, dashboard_address=None, silence_logs=logging.CRITICAL)


def dask_results(tasks: list, address: str = "local", workers: int | None = None, client=None,
                 batch_size: int | None = None):
    """Yield (index, result) for tasks [(path, options)] on Dask, in ``batches`` (sized from the
    cluster's worker threads): ``address`` a scheduler (``tcp://HOST:8786``; the logs must be
    readable at the same paths on its workers, and torsion-ecu installed there) or ``local`` (a
    LocalCluster of ``workers`` processes), or on a given ``client``.  A batch that failed (its
    worker died as often as the scheduler allows) runs again one log a task; a log that fails
    alone too is its error row."""
    distributed = require_dask()
    if not tasks:
        return
    cluster = None
    if client is None:
        if address == "local":
            cluster = local_cluster(workers)
            client = distributed.Client(cluster)
        else:
            try:
                client = distributed.Client(address, timeout="20s")
            except (OSError, TimeoutError, ValueError) as exc:
                from dbc.errors import UsageError
                raise UsageError(f"--dask {address}: cannot connect: {' '.join(str(exc).split())}") from None
        own = True
    else:
        own = False
    try:
        workers = sum(client.nthreads().values()) or workers or os.cpu_count() or 1
        tasks = [(str(p), o) for p, o in tasks]
        batch_of, retried = {}, set()           # future key → its task indices; the keys of logs run alone again

        def submit(batch_list: list) -> list:
            futures = client.map(analyse_batch, [[tasks[i] for i in b] for b in batch_list], pure=False)
            batch_of.update((f.key, b) for f, b in zip(futures, batch_list))
            return futures

        finished = distributed.as_completed(submit(batches(len(tasks), workers, batch_size)))
        for fut in finished:
            batch = batch_of.pop(fut.key)
            if fut.status == "finished":
                yield from zip(batch, fut.result())
            elif fut.key in retried:
                yield batch[0], died(fut.exception() or RuntimeError(fut.status))
            else:   # its worker died (the scheduler's allowed-failures spent): each log alone
                singles = submit([[i] for i in batch])
                retried.update(f.key for f in singles)
                finished.update(singles)
            fut.release()
    finally:
        if own:
            client.close()
            if cluster is not None:
                cluster.close()
