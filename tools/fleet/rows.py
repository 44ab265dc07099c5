"""One table row per analysed start: the ``tools.analyze --json`` start entry, flattened.

``rows_of(analysis, vehicle, source)`` turns a tools.analyze.LogAnalysis (or a list of its
StartResult) into dicts whose keys are the JSON keys (nested dicts as ``"a.b"``: std_errors.keq,
truth.…; lists stay lists) plus ``vehicle``, ``source`` (the log's path) and ``error`` (None).
"""
from __future__ import annotations


def flatten(entry: dict, prefix: str = "") -> dict:
    """{"a": {"b": 1}} → {"a.b": 1}; other values as they are."""
    out = {}
    for key, value in entry.items():
        name = f"{prefix}{key}"
        if isinstance(value, dict):
            out.update(flatten(value, f"{name}."))
        else:
            out[name] = value
    return out


def rows_of(analysis, vehicle: str, source: str) -> list[dict]:
    """One row per start of ``analysis`` (a LogAnalysis or a list of StartResult)."""
    starts = getattr(analysis, "starts", analysis)
    return [{**flatten(start.to_dict()), "vehicle": vehicle, "source": str(source), "error": None}
            for start in starts]
