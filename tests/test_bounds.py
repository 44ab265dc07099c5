"""Bounded by construction (issue 17, points 4 and 5): line-less logs, parameter ranges, DBC
cycle times, the ECU's retained reports.  Each test fails on the code before the fix."""
from __future__ import annotations

import io
import os
import subprocess
import sys
from pathlib import Path

import pytest

import dbc
from tools.logio.base import MAX_LINE, MAX_TEXT_LINE, LogError
from tools.logio.readers import LogSource

ROOT = Path(__file__).resolve().parents[1]
TEXT_FORMATS = (".log", ".asc", ".csv", ".trc")
RSS_LIMIT_MB = 200

# The CLI in a child of its own: its peak RSS from getrusage, and an address-space guard
# (RLIMIT_DATA 1 GiB) so that an unbounded reader fails with MemoryError instead of eating
# the machine (before the fix: 4.1 GiB for a 2 GB .asc/.csv, over 6 GiB for a .trc).
CHILD = """
import importlib, resource, sys
resource.setrlimit(resource.RLIMIT_DATA, (1 << 30, 1 << 30))
rc = importlib.import_module(sys.argv[1]).main(sys.argv[2:])
print("maxrss_kb", resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)
sys.exit(rc)
"""


def run_cli(module: str, *args: str, timeout: float = 120):
    """(exit code, stderr, peak RSS in MB) of tools.<module>.main(args) in a child process."""
    proc = subprocess.run([sys.executable, "-c", CHILD, module, *args], cwd=ROOT, capture_output=True,
                          text=True, timeout=timeout,
                          env={**os.environ, "PYTHONPATH": str(ROOT), "OPENBLAS_NUM_THREADS": "1"})
    rss = [int(line.split()[1]) for line in proc.stdout.splitlines() if line.startswith("maxrss_kb ")]
    return proc.returncode, proc.stderr, (rss[0] / 1024 if rss else None)


def sparse(path: Path, size: int, head: bytes = b"") -> Path:
    """``head``, then zero bytes up to ``size``: a hole, no disk space."""
    with open(path, "wb") as f:
        f.write(head)
        f.truncate(len(head) + size)
    return path


def one_error_line(err: str, path) -> str:
    lines = [line for line in err.splitlines() if line.strip()]
    assert "Traceback" not in err, err
    errors = [line for line in lines if line.startswith("error:")]
    assert len(errors) == 1, err
    assert str(path) in errors[0]
    return errors[0]


@pytest.mark.parametrize("cli", ["tools.analyze", "tools.decode"])
@pytest.mark.parametrize("ext", TEXT_FORMATS)
def test_line_less_2gb_log_is_refused_in_bounded_memory(tmp_path, cli, ext):
    path = sparse(tmp_path / f"big{ext}", 2 << 30)
    extra = ["-q"] if cli == "tools.analyze" else ["--dbc", str(dbc.DBC_PATH), "--out", str(tmp_path / "out"), "-q"]
    rc, err, rss_mb = run_cli(cli, str(path), *extra)
    line = one_error_line(err, path)
    assert rc == 2, err
    assert "line" in line and ("longer than" in line or "no line end" in line), line
    assert rss_mb is not None and rss_mb < RSS_LIMIT_MB, f"peak RSS {rss_mb} MB"


def plant_log(tmp_path: Path, ext: str) -> tuple[Path, int]:
    from plant.__main__ import main as plant_main

    path = tmp_path / f"plant{ext}"
    with open(os.devnull, "w") as null:
        old, sys.stdout = sys.stdout, null
        try:
            assert plant_main(["--log", str(path), "--starts", "1", "--idle", "0.2"]) == 0
        finally:
            sys.stdout = old
    n = sum(len(c) for c in LogSource([path]))
    assert n > 500
    return path, n


@pytest.mark.parametrize("ext", (".asc", ".csv", ".trc"))
def test_frames_before_an_over_long_line_are_kept_and_counted(tmp_path, ext):
    path, n = plant_log(tmp_path, ext)
    sparse(path, 2 << 30, path.read_bytes())          # the log, then a 2 GB line without an end
    source, got = LogSource([path]), 0
    with pytest.raises(LogError) as info:
        for chunk in source:
            got += len(chunk)
    assert got == n and source.counts.read == n
    assert f"longer than {MAX_TEXT_LINE} characters" in str(info.value) and f"{n} frames read" in str(info.value)


def test_candump_over_long_line_after_frames_is_skipped_and_counted(tmp_path):
    path, n = plant_log(tmp_path, ".log")
    sparse(path, 64 << 20, path.read_bytes())         # 64 MiB of zeros: one malformed line
    source = LogSource([path])
    assert sum(len(c) for c in source) == n and source.counts.malformed_lines == 1


def test_candump_first_line_over_the_limit_is_not_candump_text():
    with pytest.raises(LogError, match="no line end"):
        list(LogSource([io.BytesIO(b"x" * (MAX_LINE + 1) + b"\n(1.0) can0 123#01\n")]))
    assert sum(len(c) for c in LogSource([io.BytesIO(b"x" * MAX_LINE + b"\n(1.0) can0 123#01\n")])) == 1


def test_text_reader_line_limit_is_exact(tmp_path):
    path, n = plant_log(tmp_path, ".csv")
    lines = path.read_text().splitlines(keepends=True)
    ok = tmp_path / "ok.csv"
    ok.write_text(lines[0] + "x" * MAX_TEXT_LINE + "\n" + "".join(lines[1:]))
    with pytest.raises(LogError, match="corrupt or unsupported"):      # python-can's own error
        list(LogSource([ok]))
    bad = tmp_path / "bad.csv"
    bad.write_text(lines[0] + "x" * (MAX_TEXT_LINE + 1) + "\n" + "".join(lines[1:]))
    with pytest.raises(LogError, match="line 2 is longer"):
        list(LogSource([bad]))
