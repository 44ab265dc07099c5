"""The tool version in the fleet table and in the cache key: the package version plus a hash
of the code that computes a result (``0.1.0+src.1a2b3c4d5e6f``), so that a cached result is
never reused after that code changed, even where the version number did not move."""
from __future__ import annotations

import functools
import hashlib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
# what a log's results depend on: the DBC contract, the ECU, the offline replay and log I/O
RESULT_CODE = ("dbc", "ecu", "tools/analyze.py", "tools/replay.py", "tools/plot.py", "tools/logio", "tools/rig",
               "tools/fleet/engines.py")


def package_version() -> str:
    try:
        from importlib.metadata import PackageNotFoundError, version
        return version("torsion-ecu")
    except (ImportError, PackageNotFoundError):
        return "unknown"


@functools.lru_cache(maxsize=1)
def source_hash() -> str:
    """SHA-256 (12 hex digits) over the paths and bytes of RESULT_CODE's .py and .dbc files."""
    h = hashlib.sha256()
    for name in RESULT_CODE:
        p = ROOT / name
        files = sorted(p.rglob("*")) if p.is_dir() else [p]
        for f in files:
            if f.suffix in (".py", ".dbc") and f.is_file() and "__pycache__" not in f.parts:
                h.update(f.relative_to(ROOT).as_posix().encode() + b"\0" + f.read_bytes() + b"\0")
    return h.hexdigest()[:12]


@functools.lru_cache(maxsize=1)
def tool_version() -> str:
    return f"{package_version()}+src.{source_hash()}"
