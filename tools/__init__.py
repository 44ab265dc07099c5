"""The offline and command-line tools.  Each CLI is a module with a Python API under it:

* ``tools.analyze``: ``analyze(paths, dbc=None, mapping=None, params=None, **options)`` →
  ``[StartResult]`` (``analyze_logs`` for everything the --json holds); ``python -m tools.analyze``;
* ``tools.decode``: ``decode_arrays(paths, dbc, as_dataframes=False)`` → per-message arrays;
  ``python -m tools.decode``;
* ``tools.demo``, ``tools.inject``: plant and ECU as processes, the fault relay;
* ``tools.plot`` (figures, table), ``tools.cli`` (the one ``error:`` policy);
* ``tools.logio`` (log I/O) and ``tools.rig`` (processes, fake bus, vcan).

No module is imported here: ``import tools`` costs nothing; import the one you use.  Run as a
program (``python -m tools.X``: this package is imported first, while ``sys.argv[0]`` is still
``-m``), numpy's BLAS is pinned to one thread before numpy loads, as in ``python -m ecu`` and
``python -m plant``: the tools' matrices are tiny, and OpenBLAS's worker threads doubled the CPU
time of ``tools.analyze`` (20 starts: 2.2-2.5 s user for 1.5-1.7 s wall) without making it faster.
The environment can still override it; a library import leaves the caller's process alone.
"""
import os as _os
import sys as _sys

if _sys.argv[:1] == ["-m"]:
    for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        _os.environ.setdefault(_var, "1")
__all__ = ["analyze", "decode", "demo", "inject", "plot", "cli", "logio", "rig"]
