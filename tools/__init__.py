"""The offline and command-line tools.  Each CLI is a module with a Python API under it:

* ``tools.analyze``: ``analyze(paths, dbc=None, mapping=None, params=None, **options)`` →
  ``[StartResult]`` (``analyze_logs`` for everything the --json holds); ``python -m tools.analyze``;
* ``tools.decode``: ``decode_arrays(paths, dbc, as_dataframes=False)`` → per-message arrays;
  ``python -m tools.decode``;
* ``tools.demo``, ``tools.inject``: plant and ECU as processes, the fault relay;
* ``tools.plot`` (figures, table), ``tools.cli`` (the one ``error:`` policy);
* ``tools.logio`` (log I/O) and ``tools.rig`` (processes, fake bus, vcan).

No module is imported here: ``import tools`` costs nothing; import the one you use.
"""
__all__ = ["analyze", "decode", "demo", "inject", "plot", "cli", "logio", "rig"]
