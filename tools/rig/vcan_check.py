"""python -m tools.rig.vcan_check — one run on a real SocketCAN vcan: candump + ECU + plant traffic.

Runs where the kernel has SocketCAN and ``vcan0`` is up (a Linux rig, or inside
``run-in-vcan-vm``; tests/test_vcan.py drives it; ``--setup`` first runs tools/rig/vcan_setup.sh).
Each phase:

1. ``candump -L <channel>`` captures everything to ``<phase>.capture.log`` (and a plain
   ``candump <channel>``, the format users pipe into ``cantools decode``, to ``<phase>.candump.txt``);
2. ``python -m ecu -i socketcan -c <channel> --max-starts N`` runs until N reports;
3. the plant traffic comes from ``canplayer -I LOG <channel>=<iface in LOG>`` (phase
   ``replay``: a log recorded by ``python -m plant --log``, simulated timestamps, replayed
   with its timing) or from ``python -m plant -i socketcan -c <channel>`` (phase ``live``);
4. after the ECU has exited, candump gets time to drain its socket, then SIGTERM.

Everything a phase produced goes to ``--out``: ``<phase>.capture.log`` (candump -L text),
``<phase>.ecu.jsonl`` (the ECU's JSON lines), ``<phase>.ecu.stderr``, ``<phase>.plant.jsonl``
(live), and ``vcan_check.json`` (timings, exit codes, environment).  Exit status 0 when every
phase ran to its end (the checks themselves are the caller's), 1 otherwise.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from tools.rig.procs import Proc, bus_args  # noqa: E402

_IFACE_RX = re.compile(rb"^\(\d+\.\d+\)\s+(\S+)\s")


def log_interface(path: Path) -> str:
    """The interface name written in a candump-format log (first frame line)."""
    with open(path, "rb") as f:
        for line in f:
            m = _IFACE_RX.match(line)
            if m:
                return m.group(1).decode()
    raise ValueError(f"{path}: no candump frame line")


def _now() -> float:
    return time.monotonic()


class Candump:
    """candump [OPTIONS] CHANNEL > file, with a larger socket receive buffer."""

    def __init__(self, channel: str, path: Path, rcvbuf: int, options=("-L",)):
        self.path = path
        self.file = open(path, "wb")
        self.popen = subprocess.Popen(["candump", *options, "-r", str(rcvbuf), channel],
                                      stdout=self.file, stderr=subprocess.PIPE)

    def stop(self, drain_s: float = 0.0) -> dict:
        time.sleep(drain_s)
        if self.popen.poll() is None:
            self.popen.send_signal(signal.SIGTERM)
            try:
                self.popen.wait(10)
            except subprocess.TimeoutExpired:
                self.popen.kill()
                self.popen.wait()
        self.file.close()
        err = self.popen.stderr.read().decode(errors="replace")
        return {"rc": self.popen.returncode, "stderr": err[-2000:]}


def wait_for_ecu(ecu: Proc, max_starts: int, timeout: float, grace: float = 3.0) -> str:
    """Until the ECU exits by itself (--max-starts reports), or every start it began is decided
    (reported or aborted) and `grace` s passed without it exiting, or `timeout` s: how it ended."""
    deadline = _now() + timeout
    decided_at = None
    while ecu.popen.poll() is None:
        now = _now()
        if now > deadline:
            return "timeout"
        decided = len(ecu.of_kind("report")) + len(ecu.of_kind("start_aborted"))
        if decided >= max_starts:
            decided_at = decided_at or now
            if now - decided_at > grace:
                return "aborted"
        time.sleep(0.1)
    ecu.wait(10)
    return "exited"


def run_phase(phase: str, args, work: Path) -> dict:
    """One capture: candump, ECU, then canplayer replay or a live plant."""
    info: dict = {"phase": phase}
    t0 = _now()
    dump = Candump(args.channel, work / f"{phase}.capture.log", args.rcvbuf)
    # and as the rig's third terminal has it (`candump vcan0 | cantools decode ...`): no -L
    plain = Candump(args.channel, work / f"{phase}.candump.txt", args.rcvbuf, options=())
    time.sleep(0.2)                     # candump has its socket bound before the ECU talks
    env = {"PYTHONHASHSEED": "0"}
    ecu = Proc("ecu", ["ecu", *bus_args("socketcan", args.channel),
                       "--max-starts", str(args.max_starts)], env=env)
    plant = None
    try:
        ready = ecu.wait_for("ready", args.ready_timeout)
        info["ecu_ready_s"] = round(_now() - t0, 3)
        info["ecu_ready"] = ready
        time.sleep(args.settle)         # a few idle ticks before the first plant frame
        t_send = _now()
        if phase == "replay":
            iface = log_interface(Path(args.replay))
            cmd = ["canplayer", "-I", str(args.replay), f"{args.channel}={iface}"]
            info["canplayer_cmd"] = " ".join(cmd)
            cp = subprocess.run(cmd, capture_output=True, text=True, timeout=args.timeout)
            info["canplayer_rc"] = cp.returncode
            info["canplayer_stderr"] = cp.stderr[-2000:]
            info["send_wall_s"] = round(_now() - t_send, 3)
        else:
            plant = Proc("plant", ["plant", *bus_args("socketcan", args.channel),
                                   *args.plant_args.split()], env=env)
            plant.wait(args.timeout)
            info["plant_rc"] = plant.popen.returncode
            info["plant_events"] = plant.events
            info["plant_stderr"] = plant.stderr()[-2000:]
            info["send_wall_s"] = round(_now() - t_send, 3)
        info["ecu_exit"] = wait_for_ecu(ecu, args.max_starts, args.report_timeout)
        info["ecu_timeout"] = info["ecu_exit"] != "exited"
    finally:
        rc = ecu.stop()
        if plant is not None:
            plant.stop()
        info["ecu_rc"] = rc
        info["candump"] = dump.stop(args.drain)
        info["candump_plain"] = plain.stop()
        (work / f"{phase}.ecu.jsonl").write_text("".join(json.dumps(e) + "\n" for e in ecu.events))
        (work / f"{phase}.ecu.stderr").write_text(ecu.stderr())
        if plant is not None:
            (work / f"{phase}.plant.jsonl").write_text("".join(json.dumps(e) + "\n" for e in plant.events))
    info["wall_s"] = round(_now() - t0, 3)
    info["ok"] = (info["ecu_rc"] == 0 and not info.get("ecu_timeout")
                  and info.get("canplayer_rc", info.get("plant_rc")) == 0)
    return info


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m tools.rig.vcan_check", description=__doc__.split("\n\n")[0])
    p.add_argument("--out", required=True, type=Path, help="directory for captures and results")
    p.add_argument("--channel", default="vcan0")
    p.add_argument("--setup", action="store_true", help="first bring the channel up (tools/rig/vcan_setup.sh)")
    p.add_argument("--phases", default="replay", help="comma-separated: replay, live (in this order)")
    p.add_argument("--replay", help="plant log (candump format) for the replay phase")
    p.add_argument("--plant-args", default="--starts 1 --idle 0.3 --initial-rest 0.2",
                   help="arguments of the live plant")
    p.add_argument("--max-starts", type=int, default=1)
    p.add_argument("--rcvbuf", type=int, default=8 << 20, help="candump socket receive buffer (bytes)")
    p.add_argument("--ready-timeout", type=float, default=120.0)
    p.add_argument("--report-timeout", type=float, default=60.0,
                   help="s the ECU gets for its reports after the plant traffic ended")
    p.add_argument("--timeout", type=float, default=120.0, help="limit of canplayer / the live plant")
    p.add_argument("--settle", type=float, default=0.5, help="s between ECU ready and the first plant frame")
    p.add_argument("--drain", type=float, default=1.0, help="s for candump to drain after the ECU exited")
    args = p.parse_args(argv)
    phases = [s for s in args.phases.split(",") if s]
    if "replay" in phases and not args.replay:
        p.error("--replay LOG is needed for the replay phase")
    args.out.mkdir(parents=True, exist_ok=True)
    if args.setup:                    # idempotent: uses an existing interface
        r = subprocess.run(["bash", str(ROOT / "tools" / "rig" / "vcan_setup.sh"), args.channel],
                           capture_output=True, text=True)
        if r.returncode:
            print(r.stderr.strip(), file=sys.stderr)
            return 1
    summary = {"uname": platform.uname()._asdict(), "in_vm": os.environ.get("VCANVM") == "1",
               "python": sys.executable, "phases": []}
    t0 = _now()
    with tempfile.TemporaryDirectory(prefix="vcan_check.") as tmp:
        work = Path(tmp)
        for phase in phases:
            try:
                summary["phases"].append(run_phase(phase, args, work))
            except Exception as exc:   # noqa: BLE001 - reported to the caller in the JSON
                summary["phases"].append({"phase": phase, "ok": False, "error": f"{type(exc).__name__}: {exc}"})
        for f in work.iterdir():
            shutil.copyfile(f, args.out / f.name)
    summary["wall_s"] = round(_now() - t0, 3)
    (args.out / "vcan_check.json").write_text(json.dumps(summary, indent=1))
    ok = all(ph.get("ok") for ph in summary["phases"])
    print(json.dumps({"event": "vcan_check", "ok": ok, "wall_s": summary["wall_s"],
                      "phases": {ph["phase"]: ph.get("ok") for ph in summary["phases"]}}), flush=True)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
