"""Live runs for tools.bench: plant, ECU, listener and load generator as OS processes on a
fresh udp_multicast group each (run inside a private network namespace)."""
from __future__ import annotations

import json
import os
import tempfile
import time
from pathlib import Path

import numpy as np

from tools.rig.procs import Proc, bus_args, unique_group


def multicast_allowed() -> bool:
    return os.environ.get("IN_PRIVATE_NETNS") == "1" or os.environ.get("CAN_ALLOW_MULTICAST") == "1"


def _vm_hwm_mb(pid: int) -> float | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return round(int(line.split()[1]) / 1024, 1)
    except OSError:
        pass
    return None


def _first_after(t: np.ndarray, ids: np.ndarray, can_id: int, t_spawn: float):
    sel = t[(ids == can_id) & (t >= t_spawn)]
    return round(float(sel.min()) - t_spawn, 3) if sel.size else None


def timing_run(seconds: float, ecu_args=(), plant_args=()) -> dict:
    """Listener, ECU and plant for ``seconds``: output timing of both, start-up, ECU memory;
    ``ecu_args``/``plant_args``: extra command-line options of each."""
    from tools.bench.bus import timing
    from tools.bench.machine import cpu_times, steal_pct

    group = unique_group()
    tmp = Path(tempfile.mkdtemp(prefix="bench_bus_"))
    listen = Proc("listener", ["tools.bench.bus", "listen", "--channel", group, "--seconds",
                               str(seconds + 8), "--out", str(tmp / "frames.npz")])
    procs = [listen]
    try:
        listen.wait_for("ready", 30)
        t_ecu = time.time()
        ecu = Proc("ecu", ["ecu", *bus_args("udp_multicast", group), *ecu_args])
        procs.append(ecu)
        ecu_ready = ecu.wait_for("ready", 60)
        t_ecu_ready = time.time()
        t_plant = time.time()
        starts = int(seconds / 3.56) + 2
        plant = Proc("plant", ["plant", *bus_args("udp_multicast", group), "--starts", str(starts),
                               "--initial-rest", "0.2", *plant_args])
        procs.append(plant)
        plant.wait_for("ready", 60)
        t_plant_ready = time.time()
        cpu0 = cpu_times()
        time.sleep(seconds)
        steal = steal_pct(cpu0, cpu_times())
        rss = _vm_hwm_mb(ecu.popen.pid)
        plant.stop()
        ecu.stop()
        listen.wait(timeout=seconds + 30)
        data = np.load(tmp / "frames.npz")
        t, ids = data["t"], data["id"]
        stopped = (ecu.of_kind("stopped") or [{}])[-1]
        # steady state only: from the plant's first frame on, until it stopped
        t_from = t[ids == 0x100].min() if (ids == 0x100).any() else t_plant
        t_to = t[ids == 0x100].max() if (ids == 0x100).any() else t.max()
        keep = (t >= t_from) & (t <= t_to)
        return {"seconds": seconds, "timing": timing(t[keep], ids[keep]), "steal_pct": steal,
                "ecu_args": list(ecu_args), "ecu_timing": ecu_ready.get("timing"),
                "analysis_ms": [e.get("analysis_ms") for e in ecu.of_kind("report") if e.get("analysis_ms") is not None],
                "ecu_warnings": [ln for ln in ecu.stderr_lines if ln.startswith("warning:")],
                "ecu_rss_mb": rss, "ecu_stopped": {k: stopped.get(k) for k in
                                                   ("ticks", "overruns", "skipped_ticks", "tick_ms_p50", "tick_ms_p99",
                                                    "tick_ms_max", "tick_cpu_ms_p99", "tick_cpu_ms_max", "reports",
                                                    "send_late_ms_p50", "send_late_ms_p99", "send_late_ms_max",
                                                    "wake_late_ms_p50", "wake_late_ms_p99", "wake_late_ms_max",
                                                    "gc_collections", "prewarm_cpu_ms_p50", "prewarm_cpu_ms_p99",
                                                    "prewarms", "prewarms_late", "prewarms_skipped",
                                                    "prewarm_stopped_ms", "idle_rx_frames", "idle_rx_stopped",
                                                    "idle_rx_cpu_ms_p50", "idle_rx_cpu_ms_p99")},
                "startup": {"ecu_ready_s": round(t_ecu_ready - t_ecu, 3),
                            "ecu_first_frame_s": _first_after(t, ids, 0x200, t_ecu),
                            "plant_ready_s": round(t_plant_ready - t_plant, 3),
                            "plant_first_frame_s": _first_after(t, ids, 0x100, t_plant)}}
    finally:
        for p in procs:
            p.stop()


class _Generator:
    """tools.bench.bus gen, prepared first; go() starts the sending."""

    def __init__(self, group: str, rate: float, seconds: float):
        self.go_file = Path(tempfile.mkdtemp(prefix="bench_go_")) / "go"
        self.seconds = seconds
        self.proc = Proc("gen", ["tools.bench.bus", "gen", "--channel", group, "--rate", str(rate),
                                 "--seconds", str(seconds), "--go", str(self.go_file)])
        self.proc.wait_for("ready", 60)

    def run(self) -> dict:
        self.go_file.touch()
        try:
            return self.proc.wait_for("done", self.seconds + 60)
        finally:
            self.proc.stop()


def ecu_under_load(rate: float, seconds: float) -> dict:
    """One ECU process fed plant frames plus filler up to ``rate`` frames/s."""
    group = unique_group()
    gen = _Generator(group, rate, seconds)
    ecu = Proc("ecu", ["ecu", *bus_args("udp_multicast", group)])
    try:
        ecu.wait_for("ready", 60)
        time.sleep(0.5)
        sent = gen.run()
        time.sleep(0.3)
        ecu.stop()
        s = (ecu.of_kind("stopped") or [{}])[-1]
    finally:
        ecu.stop()
        gen.proc.stop()
    frames = s.get("frames", {})
    rejected = frames.get("rejected", {})
    got = frames.get("accepted", 0) + sum(rejected.values())        # inputs + filler (unknown IDs)
    want = sent["sent"] - sent["sent_plant"] // 3                    # PlantTruth is ignored, not counted
    lost = max(0, want - got)
    return {"target_rate": rate, "sent_rate": round(sent["rate"]), "sent": sent["sent"],
            "late_slots": sent["late_slots"], "received_inputs": got, "lost": lost,
            "e2e_lost_frames": frames.get("lost_frames"), "overruns": s.get("overruns"),
            "ticks": s.get("ticks"), "tick_ms_p99": s.get("tick_ms_p99"), "tick_ms_max": s.get("tick_ms_max"),
            "ok": lost == 0 and s.get("overruns") == 0 and not frames.get("lost_frames")}


def udp_receive(rate: float, seconds: float) -> dict:
    """A bare python-can receiver: does udp_multicast itself deliver every frame?"""
    group = unique_group()
    gen = _Generator(group, rate, seconds)
    counter = Proc("count", ["tools.bench.bus", "count", "--channel", group, "--seconds", str(seconds + 30)])
    try:
        counter.wait_for("ready", 30)
        sent = gen.run()
        done = counter.wait_for("done", 40)
    finally:
        counter.stop()
        gen.proc.stop()
    got = done["received"]
    return {"target_rate": rate, "sent_rate": round(sent["rate"]), "sent": sent["sent"],
            "received": got, "lost": sent["sent"] - got, "ok": got >= sent["sent"],
            "recv_cpu_us_per_frame": done.get("cpu_us_per_frame")}


def load_run(rates, seconds: float, udp_rates=()) -> dict:
    """Ascending rates until the ECU fails twice, then until udp_multicast drops.  A failed
    ECU step is run once more (a shared machine can stall a process for a tick): it fails
    only if both runs do; the clean rate is the highest below the first failed step."""
    ecu_steps, udp_steps, failed = [], [], 0
    for rate in rates:
        step = ecu_under_load(rate, seconds)
        if not step["ok"]:
            retry = ecu_under_load(rate, seconds)
            retry["first_try"] = step
            step = retry
        ecu_steps.append(step)
        failed += not step["ok"]
        if failed >= 2:
            break
    for rate in sorted(set(rates) | set(udp_rates)):
        step = udp_receive(rate, seconds)
        udp_steps.append(step)
        if not step["ok"]:
            break
    first_bad = next((i for i, s in enumerate(ecu_steps) if not s["ok"]), len(ecu_steps))
    ok = [s["sent_rate"] for s in ecu_steps[:first_bad]]
    good_udp = [s["sent_rate"] for s in udp_steps if s["ok"]]
    bad_udp = [s["sent_rate"] for s in udp_steps if not s["ok"]]
    return {"ecu": ecu_steps, "udp": udp_steps, "ecu_max_ok_rate": max(ok) if ok else None,
            "udp_max_lossless_rate": max(good_udp) if good_udp else None,
            "udp_first_loss_rate": bad_udp[0] if bad_udp else None}


if __name__ == "__main__":      # python -m tools.bench.live SECONDS [ECU OPTIONS...]
    import sys
    print(json.dumps(timing_run(float(sys.argv[1]) if len(sys.argv) > 1 else 5.0, sys.argv[2:]), indent=1))


def _spread(values) -> dict | None:
    """min / median / max of the runs' figures (None ones left out)."""
    v = sorted(x for x in values if x is not None)
    return {"min": v[0], "median": float(np.median(v)), "max": v[-1], "runs": len(v)} if v else None


def two_process_run(cycle_ms: float, seconds: float, ecu_args=()) -> dict:
    """One live run, plant (at ``cycle_ms``) and ECU as two processes: the ECU's own tick
    figures (its `stopped` line), its post-start analyses (the `report` lines) and the
    listener's cyclic jitter."""
    r = timing_run(seconds, ecu_args, ("--cycle-ms", f"{cycle_ms:g}"))
    s = r["ecu_stopped"]
    jitter = {name: (r["timing"].get(name) or {}).get("jitter_ms", {}).get("p99")
              for name in ("EcuTorqueEstimate", "EcuStatus")}
    return {"cycle_ms": cycle_ms, "seconds": seconds, "ticks": s.get("ticks"), "overruns": s.get("overruns"),
            "tick_ms_p50": s.get("tick_ms_p50"), "tick_ms_p99": s.get("tick_ms_p99"),
            "tick_ms_max": s.get("tick_ms_max"), "tick_cpu_ms_p99": s.get("tick_cpu_ms_p99"),
            "prewarm_cpu_ms_p99": s.get("prewarm_cpu_ms_p99"), "prewarms_skipped": s.get("prewarms_skipped"),
            "idle_rx_cpu_ms_p99": s.get("idle_rx_cpu_ms_p99"), "idle_rx_frames": s.get("idle_rx_frames"),
            "reports": s.get("reports"), "analysis_ms_max": max(r["analysis_ms"], default=None),
            "analysis_ms": r["analysis_ms"], "jitter_ms_p99": jitter, "sched_fifo": (r.get("ecu_timing") or {}).get("sched_fifo")}


LIVE_FIGURES = ("tick_ms_p50", "tick_ms_p99", "tick_ms_max", "tick_cpu_ms_p99", "prewarm_cpu_ms_p99",
                "idle_rx_cpu_ms_p99", "overruns",
                "analysis_ms_max")


def two_process_figures(cycles_ms=(10.0, 1.0), seconds: float = 15.0, repeat: int = 3, ecu_args=()) -> dict:
    """``repeat`` two-process runs per input cycle; per figure min / median / max over the runs."""
    out = {}
    for cycle_ms in cycles_ms:
        runs = [two_process_run(cycle_ms, seconds, ecu_args) for _ in range(repeat)]
        spread = {k: _spread([run[k] for run in runs]) for k in LIVE_FIGURES}
        for name in ("EcuTorqueEstimate", "EcuStatus"):
            spread[f"{name}_jitter_ms_p99"] = _spread([run["jitter_ms_p99"][name] for run in runs])
        out[f"{cycle_ms:g}ms"] = {"cycle_ms": cycle_ms, "seconds": seconds, "repeat": repeat,
                                  "ecu_args": list(ecu_args), "spread": spread, "runs": runs}
    return out
