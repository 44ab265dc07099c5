"""tools.fleet — a fleet's logs on all cores or on a Dask cluster, into one table of starts.

    python -m tools.fleet DIR --out starts.parquet [--workers N | --dask tcp://HOST:8786|local]

Python API (nothing is imported here: ``import tools.fleet`` costs nothing; import the module):

* ``tools.fleet.discover``: ``discover(dir, options)``, ``read_manifest(csv, options)`` →
  ``[LogEntry(path, source, vehicle, options)]``; ``AnalysisOptions`` (tools.analyze's options);
* ``tools.fleet.runner``: ``run_fleet(entries, cache_path, engine="pool"|"dask", workers)`` →
  ``FleetRun`` (``.rows``: the table's rows, sorted; counts; worker CPU and peak RSS);
* ``tools.fleet.engines``: ``analyse_log(path, options)`` (the one task), ``pool_results``,
  ``dask_results``, ``local_cluster``;
* ``tools.fleet.table``: ``rows_of``, ``write_table``, ``read_table`` (the column rules);
* ``tools.fleet.cache``: the SQLite cache keyed by content, options and tool version.
"""
__all__ = ["discover", "runner", "engines", "table", "cache", "version"]
