"""What a bench figure was measured on: the machine, the software, the commit and the command,
written into the JSON (``meta.machine``) and above the README's table."""
from __future__ import annotations

import os
import platform
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def cpu_model(cpuinfo: str) -> str | None:
    """The first 'model name' of /proc/cpuinfo's text (None when it has none, e.g. on ARM)."""
    for line in cpuinfo.splitlines():
        key, _, value = line.partition(":")
        if key.strip() in ("model name", "Model", "Hardware") and value.strip():
            return " ".join(value.split())
    return None


def _read(path: str) -> str:
    try:
        return Path(path).read_text(errors="replace")
    except OSError:
        return ""


def _version(module: str) -> str | None:
    try:
        from importlib.metadata import version
        return version(module)
    except Exception:  # noqa: BLE001 - not installed: no version
        return None


def git_commit(root: Path = ROOT) -> dict | None:
    """HEAD's commit and whether the working tree has changes (None outside a git checkout)."""
    try:
        head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True, timeout=10)
        if head.returncode != 0:
            return None
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=root,
                               capture_output=True, text=True, timeout=10)
        return {"commit": head.stdout.strip(), "dirty": bool(dirty.stdout.strip())}
    except (OSError, subprocess.SubprocessError):
        return None


def describe(argv: list[str]) -> dict:
    """The machine block: CPU model, logical cores (and those this process may use), memory,
    kernel, Python, numpy, scipy and python-can versions, the git commit, the command line."""
    mem = next((line.split()[1] for line in _read("/proc/meminfo").splitlines() if line.startswith("MemTotal:")), None)
    try:
        usable = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        usable = None
    return {"cpu_model": cpu_model(_read("/proc/cpuinfo")) or platform.processor() or None,
            "logical_cores": os.cpu_count(), "usable_cores": usable,
            "memory_gb": round(int(mem) / 2 ** 20, 1) if mem else None,
            "kernel": platform.release(), "arch": platform.machine(),
            "python": platform.python_version(), "numpy": _version("numpy"), "scipy": _version("scipy"),
            "python_can": _version("python-can"), "git": git_commit(),
            "command": " ".join(["python -m tools.bench", *argv]), "executable": sys.executable}


def cpu_times() -> dict | None:
    """The machine's CPU time so far by kind (/proc/stat's first line, clock ticks): busy
    (user+nice+system+irq+softirq), idle (idle+iowait) and steal (time a hypervisor ran
    something else while this machine's vCPUs wanted to run: no scheduling class inside the
    guest, SCHED_FIFO included, gets it back); None where there is no /proc/stat."""
    fields = _read("/proc/stat").splitlines()[:1]
    if not fields or not fields[0].startswith("cpu "):
        return None
    v = [int(x) for x in fields[0].split()[1:]]
    v += [0] * (8 - len(v))
    return {"busy": v[0] + v[1] + v[2] + v[5] + v[6], "idle": v[3] + v[4], "steal": v[7]}


def steal_pct(before: dict | None, after: dict | None) -> float | None:
    """Steal as a share of all CPU time between two cpu_times() (%, 2 decimals)."""
    if not before or not after:
        return None
    d = {k: after[k] - before[k] for k in before}
    total = sum(d.values())
    return round(100.0 * d["steal"] / total, 2) if total > 0 else None
