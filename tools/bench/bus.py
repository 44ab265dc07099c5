"""Bus-level figures for tools.bench: real processes on udp_multicast (inside a private netns).

    python -m tools.bench.bus listen --channel G --seconds S --out FILE.npz
    python -m tools.bench.bus gen --channel G --rate R --seconds S
    python -m tools.bench.bus count --channel G --seconds S

``listen`` is the independent listener: kernel receive timestamps (SO_TIMESTAMPNS, wall
clock) and IDs of every frame.  ``gen`` sends the plant's frames at their 10 ms cycle (E2E
valid) plus filler on unrelated IDs up to R frames/s in total, paced in 1 ms slots against
absolute deadlines, and prints what it sent.  ``count`` counts frames until the bus is idle.
Each prints a ``ready`` JSON line once its bus is open.
"""
from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np

NOMINAL_S = {0x100: 0.01, 0x101: 0.01, 0x1F0: 0.01, 0x200: 0.02, 0x220: 0.1}
NAMES = {0x100: "EngineData", 0x101: "IsgData", 0x1F0: "PlantTruth", 0x200: "EcuTorqueEstimate",
         0x220: "EcuStatus"}
FILLER_IDS = (0x0C0, 0x0C8, 0x130, 0x1A0, 0x2B0, 0x3E8, 0x410, 0x5F0)


def _bus(channel: str):
    from dbc.bus import open_bus
    return open_bus(argparse.Namespace(interface="udp_multicast", channel=channel))


def _ready():
    print(json.dumps({"event": "ready", "t": time.time()}), flush=True)


def listen(channel: str, seconds: float, out: str) -> None:
    bus = _bus(channel)
    _ready()
    ts, ids = [], []
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        msg = bus.recv(timeout=0.05)
        if msg is not None:
            ts.append(msg.timestamp); ids.append(msg.arbitration_id)
    bus.shutdown()
    np.savez(out, t=np.array(ts), id=np.array(ids, np.uint32))
    print(json.dumps({"event": "done", "frames": len(ts)}), flush=True)


def generate(channel: str, rate: float, seconds: float, go: str | None = None) -> None:
    """Sends from the plant's crank on (a start ends after ~3.4 s: shorter runs have no
    post-start analysis in them); with ``go``, waits for that file to exist first (all
    preparation done, so the receiver under test is not starved while it starts)."""
    import os

    import can

    from tools.bench.ecu import plant_messages

    plant = plant_messages(0.01, max(1, int(seconds / 3.5) + 1))
    filler_rate = max(0.0, rate - 300.0)
    bus = _bus(channel)
    filler = [can.Message(arbitration_id=FILLER_IDS[i % 8], is_extended_id=False,
                          data=bytes([i % 256] * 8)) for i in range(64)]
    _ready()
    while go and not os.path.exists(go):
        time.sleep(0.001)
    t0 = time.monotonic()
    sent_plant = sent_filler = late = slot = 0
    i_plant = 0
    while True:
        slot += 1
        deadline = t0 + slot * 0.001
        now = time.monotonic()
        if now < deadline:
            time.sleep(deadline - now)
        elif now - deadline > 0.001:
            late += 1
        t = slot * 0.001
        if t > seconds:
            break
        while i_plant < len(plant) and plant[i_plant].timestamp - plant[0].timestamp <= t:
            bus.send(plant[i_plant]); i_plant += 1; sent_plant += 1
        due = int(filler_rate * t) - sent_filler
        for _ in range(due):
            bus.send(filler[sent_filler % 64]); sent_filler += 1
    wall = time.monotonic() - t0
    bus.shutdown()
    print(json.dumps({"event": "done", "sent_plant": sent_plant, "sent_filler": sent_filler,
                      "sent": sent_plant + sent_filler, "seconds": wall,
                      "rate": (sent_plant + sent_filler) / wall, "late_slots": late}), flush=True)


def count(channel: str, seconds: float) -> None:
    bus = _bus(channel)
    _ready()
    n, end, last = 0, time.monotonic() + seconds, time.monotonic()
    cpu = 0.0
    while time.monotonic() < end and (n == 0 or time.monotonic() - last < 1.0):
        c0 = time.thread_time()
        if bus.recv(timeout=0.05) is not None:
            cpu += time.thread_time() - c0
            n += 1
            last = time.monotonic()
    bus.shutdown()
    print(json.dumps({"event": "done", "received": n,
                      "cpu_us_per_frame": round(1e6 * cpu / n, 2) if n else None}), flush=True)


# ------------------------------------------------------------------------- analysis
def timing(t: np.ndarray, ids: np.ndarray) -> dict:
    """Per cyclic message: period and jitter (|period - nominal|) p50/p99/max in ms, and the
    drift of the schedule (see _drift), in ppm and extrapolated to 10 minutes."""
    from tools.bench.ecu import pct

    out = {}
    for can_id, nominal in NOMINAL_S.items():
        a = np.sort(t[ids == can_id])
        if a.size < 3:
            continue
        period = np.diff(a)
        jitter = np.abs(period - nominal)
        k = np.round((a - a[0]) / nominal)
        phase = a - a[0] - k * nominal
        ref = np.median(phase)                         # the first frame may be a late one
        k = np.round((a - a[0] - ref) / nominal)
        phase = a - a[0] - ref - k * nominal
        slope, err = _drift(a - a[0], phase)
        out[NAMES[can_id]] = {
            "nominal_ms": nominal * 1e3, "frames": int(a.size), "missing": int(k[-1] + 1 - a.size),
            "period_ms": {q: round(1e3 * pct(period, v), 3) for q, v in (("p50", .5), ("p99", .99), ("max", 1.))},
            "jitter_ms": {q: round(1e3 * pct(jitter, v), 3) for q, v in (("p50", .5), ("p99", .99), ("max", 1.))},
            "periods": int(period.size), "periods_off_over_0_5ms": int((jitter > 0.0005).sum()),
            "span_s": round(float(a[-1] - a[0]), 2), "drift_ppm": round(1e6 * slope, 2),
            "drift_ms_per_10min": round(600e3 * slope, 3), "drift_2sigma_ms_per_10min": round(1200e3 * err, 3)}
    return out


def _drift(t: np.ndarray, phase: np.ndarray, bins: int = 12):
    """Slope and its standard error of the schedule's phase (arrival - t0 - k*nominal): a
    line through the median phase of each of ``bins`` time bins, so late frames (a busy
    machine; one more than half a period late even wraps to the next slot) do not count as
    drift; only a schedule that slips moves the medians."""
    if t.size < 4 * bins or t[-1] <= 0:
        return float("nan"), float("nan")
    edges = np.linspace(0.0, t[-1], bins + 1)
    which = np.clip(np.searchsorted(edges, t, side="right") - 1, 0, bins - 1)
    x, y = [], []
    for b in range(bins):
        sel = np.flatnonzero(which == b)
        if sel.size:
            x.append(float(np.median(t[sel]))); y.append(float(np.median(phase[sel])))
    x, y = np.array(x), np.array(y)
    (slope, icept), res, *_ = np.polyfit(x, y, 1, full=True)
    resid = y - (slope * x + icept)
    err = np.sqrt(resid @ resid / max(x.size - 2, 1) / max(((x - x.mean()) ** 2).sum(), 1e-12))
    return float(slope), float(err)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m tools.bench.bus")
    p.add_argument("what", choices=("listen", "gen", "count"))
    p.add_argument("--channel", required=True)
    p.add_argument("--seconds", type=float, default=10.0)
    p.add_argument("--rate", type=float, default=1000.0)
    p.add_argument("--out")
    p.add_argument("--go", help="gen: wait for this file before sending")
    a = p.parse_args(argv)
    if a.what == "listen":
        listen(a.channel, a.seconds, a.out)
    elif a.what == "gen":
        generate(a.channel, a.rate, a.seconds, a.go)
    else:
        count(a.channel, a.seconds)
    return 0


if __name__ == "__main__":
    sys.exit(main())
