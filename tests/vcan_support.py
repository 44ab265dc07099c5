"""Support for tests/test_vcan.py: where the SocketCAN test can run (native or the QEMU VM),
the run's results (capture, phases) and the offline analysis it is compared with.  Not a test
module: pytest collects nothing here."""
from __future__ import annotations

import dataclasses
import glob
import json
import math
import os
import shutil
import socket
import subprocess
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

import dbc  # noqa: E402
from tools.logio.readers import iter_can_messages, read_frames  # noqa: E402

CHANNEL = os.environ.get("VCAN_CHANNEL", "vcan0")
VM_TOOL = Path(os.environ.get("VCANVM_TOOL", ROOT.parent / "shared" / "tools" / "run-in-vcan-vm"))
SETUP = ROOT / "tools" / "rig" / "vcan_setup.sh"
REQUIRED = os.environ.get("VCAN_REQUIRED") == "1"
PLANT_ARGS = ["--starts", "1", "--idle", "0.3", "--initial-rest", "0.2"]   # seed 0: deterministic
PLANT_IDS = {"EngineData": 0x100, "IsgData": 0x101, "PlantTruth": 0x1F0}
RESULT_MESSAGES = (dbc.ECU_RESONANCE, dbc.ECU_RESONANCE_BAND, dbc.ECU_LEARNED_PARAMS_1,
                   dbc.ECU_LEARNED_PARAMS_2)
# report fields compared between the live ECU and an offline analysis of the same frames
NUMERIC = ("resonance_frequency_hz", "resonance_amplitude_nm", "paper_frequency_hz",
           "natural_frequency_hz", "damping_ratio", "keq", "gear_ratio", "inertia_isg", "inertia_ice")
PAIRS = ("band_hz", "paper_band_hz")
EXACT = ("start_id", "params_accepted", "reasons", "samples")
# Same frames, same code: only the timestamps' resolution differs (SO_TIMESTAMPNS in the ECU,
# microseconds in candump -L), so the results agree to rounding; 1e-6 relative leaves room for
# float summation order and still catches one sample more or less in the window (~1e-3).
REL_TOL = 1e-6
TS_TOL = 2e-6          # s: µs timestamps of candump -L vs ns of the ECU's socket
REPLAY_REL_TOL = 1e-4  # replayed start vs the recorded log (see the last test)
REPLAY_MAX_SAMPLES = 2
# Cycle-time bounds of the plant frames in a capture.  The long-run mean must hold tightly
# (canplayer and the plant keep absolute schedules); single intervals jitter.  Natively every
# gap stays below 4 cycles (where the ECU's 3-cycle input timeout, checked at 20 ms ticks, can
# fire and abort the start).  In the TCG VM the emulator gives no timing guarantee: measured
# on a quiet 2-core host median 10.00-10.14 ms, p99 11.2-15 ms, max 14-32 ms; with other load
# on the host (load average 3) max gaps of 63 and 128 ms and 67-98 % of intervals within
# ±2 ms.  So there the median, the mean and the bulk (within ±5 ms) are asserted and the
# largest gap is only reported; the ECU's result must match the offline analysis regardless.
CYCLE_BOUNDS = {"native": {"median_ms": 0.5, "mean_rel": 0.01, "bulk_ms": 2.0, "bulk": 0.9, "max_cycles": 4.0},
                "vm": {"median_ms": 1.0, "mean_rel": 0.02, "bulk_ms": 5.0, "bulk": 0.75, "max_cycles": None}}


# ---------------------------------------------------------------------- where to run
def _selected(config) -> bool:
    return "vcan" in (config.getoption("markexpr", "") or "") or os.environ.get("VCAN_TESTS") == "1"


def _iface_up(name: str) -> bool:
    try:
        flags = int(Path(f"/sys/class/net/{name}/flags").read_text(), 16)
    except (OSError, ValueError):
        return False
    return bool(flags & 0x1)       # IFF_UP


def _can_utils_problem() -> str | None:
    missing = [t for t in ("candump", "canplayer") if shutil.which(t) is None]
    return f"can-utils not installed ({', '.join(missing)} not on PATH)" if missing else None


def _native_problem() -> str | None:
    if not sys.platform.startswith("linux"):
        return "SocketCAN needs Linux"
    try:
        socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW).close()
    except (AttributeError, OSError) as exc:
        return f"this kernel has no SocketCAN ({exc})"
    if not _iface_up(CHANNEL):
        r = subprocess.run(["bash", str(SETUP), CHANNEL], capture_output=True, text=True)
        if r.returncode or not _iface_up(CHANNEL):
            return f"{CHANNEL} is not up and tools/rig/vcan_setup.sh failed: {r.stderr.strip()}"
    return _can_utils_problem()


def _vm_problem() -> str | None:
    if not (VM_TOOL.is_file() and os.access(VM_TOOL, os.X_OK)):
        return f"no {VM_TOOL}"
    qemu = os.environ.get("VCANVM_QEMU", "qemu-system-x86_64")
    if shutil.which(qemu) is None:
        return f"{qemu} not installed: run `{VM_TOOL} --setup` (as root, after apt-get update)"
    if not os.environ.get("VCANVM_KERNEL"):   # as run-in-vcan-vm's find_kernel looks for it
        cache = Path(os.environ.get("VCANVM_CACHE") or Path(os.environ.get("XDG_CACHE_HOME") or
                                                             Path.home() / ".cache") / "vcan-vm")
        kernels = [(k, cache / "kernel" / "lib" / "modules" / Path(k).name[len("vmlinuz-"):])
                   for k in glob.glob(str(cache / "kernel" / "boot" / "vmlinuz-*"))]
        kernels += [(k, Path("/lib/modules") / Path(k).name[len("vmlinuz-"):])
                    for k in glob.glob("/boot/vmlinuz-*")]
        if not any(glob.glob(str(m / "kernel" / "drivers" / "net" / "can" / "vcan.ko*")) for _, m in kernels):
            return f"no kernel with vcan for the VM: run `{VM_TOOL} --setup` (as root)"
    return _can_utils_problem()       # the VM runs the host's /usr/bin/candump, canplayer


def choose_mode() -> tuple[str | None, str]:
    forced = os.environ.get("VCAN_MODE")
    native = _native_problem() if forced in (None, "", "native") else "VCAN_MODE=vm"
    if native is None:
        return "native", ""
    vm = _vm_problem() if forced in (None, "", "vm") else "VCAN_MODE=native"
    if vm is None:
        return "vm", ""
    return None, f"no real SocketCAN to test on: native: {native}; VM: {vm}"


# ------------------------------------------------------------------------- results
@dataclass
class Capture:
    """A candump -L file as arrays (tools.logio)."""
    path: Path
    t: np.ndarray
    ids: np.ndarray
    data: np.ndarray

    @classmethod
    def read(cls, path: Path) -> "Capture":
        chunks = list(read_frames([path]))
        assert chunks, f"{path}: no frames"
        cat = lambda name: np.concatenate([getattr(c, name) for c in chunks])
        return cls(path, cat("timestamp"), cat("arbitration_id"), cat("data"))

    def of(self, frame_id: int):
        m = self.ids == frame_id
        return self.t[m], self.data[m]

    def plant(self):
        m = np.isin(self.ids, list(PLANT_IDS.values()))
        return self.t[m], self.ids[m], self.data[m]


@dataclass
class Phase:
    name: str
    info: dict
    capture: Capture
    events: list

    def kind(self, kind: str) -> list[dict]:
        return [e for e in self.events if e.get("event") == kind]

    @property
    def report(self) -> dict:
        reports = self.kind("report")
        if not reports:
            stopped = self.kind("stopped")
            pytest.fail(f"{self.name}: the live ECU sent no report (exit {self.info.get('ecu_rc')}, "
                        f"waited out: {bool(self.info.get('ecu_timeout'))}); its events: "
                        f"{[e for e in self.events if e.get('event') not in ('ready', 'stopped')]}; "
                        f"longest tick {stopped[0]['tick_ms_max'] if stopped else '?'} ms"
                        + _stall_hint(stopped[0]["tick_ms_max"] if stopped else None))
        return reports[0]


def _stall_hint(tick_ms_max) -> str:
    """Why a long tick matters (ecu.frames holds at most MAX_PENDING frames per input)."""
    from ecu.frames import MAX_PENDING
    limit_ms = 1e3 * MAX_PENDING * dbc.cycle_time_s(dbc.load(), dbc.ISG_DATA)
    if tick_ms_max is None or tick_ms_max < limit_ms:
        return ""
    return (f" — longer than the {limit_ms:.0f} ms of frames that ecu.frames.InputDecoder holds "
            f"between two pop_samples() (MAX_PENDING={MAX_PENDING}): the oldest were dropped "
            "uncounted, so the live ECU saw fewer samples than the capture holds")


@dataclass
class Run:
    mode: str
    out: Path
    plant_log: Path
    summary: dict
    wall_s: float
    phases: dict
    figures: dict = field(default_factory=dict)


# --------------------------------------------------------------------- offline analysis
def offline_reports(path: Path) -> list[dict]:
    """The ECU pipeline run offline over a log, as the live ECU (python -m ecu) configures it."""
    from ecu.analysis import AnalysisConfig
    from ecu.frames import InputDecoder
    from ecu.model import DrivetrainModel
    from ecu.pipeline import EcuPipeline, StartReport

    decoder = InputDecoder(dbc.load())
    pipeline = EcuPipeline(model=DrivetrainModel(), learn=True, cycle_s=decoder.cycle_s,
                           analysis_config=dataclasses.replace(AnalysisConfig(), voices_per_octave=15))
    reports = []
    for msg in iter_can_messages([path]):
        decoder.accept(msg)
        for sample in decoder.pop_samples():
            if getattr(sample, "resync", False):     # as ecu.service: a stream restarted
                pipeline.reset_estimator()
            reports += [e.to_dict() for e in pipeline.feed(sample) if isinstance(e, StartReport)]
    return reports


def analyze_cli_reports(path: Path, tmp_path: Path) -> list[dict] | None:
    """Start reports of `python -m tools.analyze LOG --json OUT` (None when that tool is absent)."""
    if not (ROOT / "tools" / "analyze.py").is_file():
        return None
    out = tmp_path / "analyze.json"
    r = subprocess.run([sys.executable, "-m", "tools.analyze", str(path), "--json", str(out), "-q"],
                       cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, f"tools.analyze failed ({r.returncode}): {r.stderr[-2000:]}"
    starts = json.loads(out.read_text()).get("starts")
    assert starts, f"tools.analyze --json: no start in {out.read_text()[:2000]}"
    return starts


def _rel(a, b) -> float:
    if a is None or b is None:
        return 0.0 if a is None and b is None else math.inf
    if a == b:
        return 0.0
    return abs(a - b) / max(abs(a), abs(b), 1e-12)


def compare_reports(live: dict, offline: dict, t_offset: float = 0.0, exact=EXACT) -> dict:
    """Differences live − offline; asserts the `exact` fields are equal."""
    for key in exact:
        assert live.get(key) == offline.get(key), f"{key}: live {live.get(key)!r}, offline {offline.get(key)!r}"
    rel = {k: _rel(live[k], offline[k]) for k in NUMERIC}
    for k in PAIRS:
        rel[k] = max(_rel(a, b) for a, b in zip(live[k], offline[k]))
    for k in live["std_errors"]:
        rel[f"std_errors.{k}"] = _rel(live["std_errors"][k], offline["std_errors"].get(k))
    dt = {k: abs(live[k] - (offline[k] + t_offset)) for k in ("t_start", "t_end")}
    return {"max_rel": max(rel.values()), "worst": max(rel, key=rel.get), "rel": rel, "dt_s": dt}
