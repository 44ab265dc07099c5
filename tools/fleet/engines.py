"""One task per log, run on a local process pool or on a Dask cluster.

``analyse_log(path, options)`` is the task: ``tools.analyze.analyze_logs([path], …)`` in the
worker, returned as a plain dict (JSON-ready).  It never raises: a log that cannot be
analysed (LogError, UsageError: a corrupt log, a bad DBC) is a result with ``error`` set and
``cacheable`` True (the same file gives the same error); anything else is an error that is
not cached, so that the next run tries again.

``pool_results(tasks, workers)`` and ``dask_results(tasks, address, workers)`` yield
``(index, result)`` as tasks finish, in any order.  The pool is concurrent.futures'
ProcessPoolExecutor (forkserver on Linux, spawn elsewhere) whose workers pin numpy's BLAS to
one thread before numpy loads; Dask's nanny pins the same variables itself
(``distributed.nanny.pre-spawn-environ``).  A worker that dies makes its task's result an
error, never the run's end.  Nothing here schedules: the executors do.

This module imports neither numpy nor the analysis at import time, so that a spawned worker
unpickling ``analyse_log`` can still pin the BLAS threads.
"""
from __future__ import annotations

import os
import sys
import time

BLAS_THREAD_VARS = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")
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


def pool_results(tasks: list, workers: int | None = None, executor=None):
    """Yield (index, result) for tasks [(path, options)] on a process pool of ``workers``
    (default: every local core), or on a given ``executor``."""
    from concurrent.futures import as_completed
    if not tasks:
        return
    own = executor is None
    if own:
        executor = pool(min(workers or os.cpu_count() or 1, len(tasks)))
    try:
        futures = {executor.submit(analyse_log, str(p), o): i for i, (p, o) in enumerate(tasks)}
        for fut in as_completed(futures):
            try:
                yield futures[fut], fut.result()
            except Exception as exc:  # noqa: BLE001 - BrokenProcessPool & co: that log's error row
                yield futures[fut], died(exc)
    finally:
        if own:
            executor.shutdown(wait=True, cancel_futures=True)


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
    """A dask.distributed LocalCluster of worker processes, one thread each."""
    import logging
    distributed = require_dask()
    return distributed.LocalCluster(n_workers=max(1, workers or os.cpu_count() or 1), threads_per_worker=1,
                                    processes=True, dashboard_address=None, silence_logs=logging.ERROR)


def dask_results(tasks: list, address: str = "local", workers: int | None = None, client=None):
    """Yield (index, result) for tasks [(path, options)] on Dask: ``address`` a scheduler
    (``tcp://HOST:8786``; the logs must be readable at the same paths on its workers, and
    torsion-ecu installed there) or ``local`` (a LocalCluster of ``workers`` processes), or on
    a given ``client``."""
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
        futures = client.map(analyse_log, [str(p) for p, _ in tasks], [o for _, o in tasks], pure=False)
        index = {f.key: i for i, f in enumerate(futures)}
        for fut in distributed.as_completed(futures):
            i = index[fut.key]
            if fut.status == "finished":
                yield i, fut.result()
            else:
                yield i, died(fut.exception() or RuntimeError(fut.status))
            fut.release()
    finally:
        if own:
            client.close()
            if cluster is not None:
                cluster.close()
