"""python -m tools.rig.attack — a hostile node that computes valid E2E CRCs (issue 17's findings).

    python -m tools.rig.attack masquerade -i udp_multicast -c GROUP [--factor 1.02] [--seconds S]
    python -m tools.rig.attack flood      -i udp_multicast -c GROUP [--rate 10000] [--at S] [--seconds S]

* ``masquerade``: for each real EngineData with counter c it hears, sends at once a copy with
  counter c+1, engine speed × ``--factor`` and a valid CRC (dbc.codec, dbc.e2e): the receiver
  then takes the copy and rejects the real c+1 as "repeated".
* ``flood``: EngineData at ``--rate`` frames/s, consecutive counters, valid CRC, engine at rest,
  from ``--at`` s after start for ``--seconds``, paced in 1 ms slots against absolute deadlines.

A test and bench rig only (it runs where the plant and the ECU run: inside a private network
namespace).  Prints ``ready`` once its bus is open and ``done`` with what it sent; SIGTERM stops it.
"""
from __future__ import annotations

import argparse
import json
import signal
import sys
import time

import can

import dbc
from dbc import ALIVE_COUNTER, e2e
from dbc.bus import add_bus_arguments, open_bus
from dbc.codec import ProtectedEncoder


def _emit(event: dict) -> None:
    print(json.dumps(event), flush=True)


def masquerade(bus, db, factor: float, seconds: float, stop) -> dict:
    enc = ProtectedEncoder(db, dbc.ENGINE_DATA)
    own: set[bytes] = set()
    sent = heard = 0
    end = time.monotonic() + seconds
    while not stop() and time.monotonic() < end:
        msg = bus.recv(timeout=0.05)
        if msg is None or msg.arbitration_id != enc.frame_id or msg.is_extended_id:
            continue
        data = bytes(msg.data)
        if data in own or len(data) != 8 or not e2e.check_crc(enc.frame_id, data):
            continue
        heard += 1
        values = db.decode_message(enc.frame_id, data, decode_choices=False)
        values[ALIVE_COUNTER] = e2e.next_counter(values[ALIVE_COUNTER])
        values["EngineSpeed"] = max(-4096.0, min(4095.0, values["EngineSpeed"] * factor))
        values.pop(dbc.CRC, None)
        fake = enc.encode(values)
        own.add(fake)
        if len(own) > 64:
            own.pop()
        bus.send(can.Message(arbitration_id=enc.frame_id, is_extended_id=False, data=fake))
        sent += 1
    return {"heard": heard, "sent": sent}


def flood(bus, db, rate: float, at: float, seconds: float, stop) -> dict:
    enc = ProtectedEncoder(db, dbc.ENGINE_DATA)
    frames = [can.Message(arbitration_id=enc.frame_id, is_extended_id=False,
                          data=enc.encode({"EngineSpeed": 0.0, "FuelInjection": 0})) for _ in range(15)]
    t_start = time.monotonic() + at
    while not stop() and time.monotonic() < t_start:
        time.sleep(0.01)
    sent = late = slot = 0
    t0 = time.monotonic()
    while not stop():
        slot += 1
        deadline = t0 + slot * 0.001
        now = time.monotonic()
        if now < deadline:
            time.sleep(deadline - now)
        elif now - deadline > 0.001:
            late += 1
        if slot * 0.001 > seconds:
            break
        for _ in range(int(rate * slot * 0.001) - sent):
            bus.send(frames[sent % 15])
            sent += 1
    wall = time.monotonic() - t0
    return {"sent": sent, "seconds": round(wall, 3), "rate": round(sent / wall) if wall > 0 else None,
            "late_slots": late}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m tools.rig.attack", description=__doc__.split("\n\n")[0])
    p.add_argument("what", choices=("masquerade", "flood"))
    add_bus_arguments(p)
    p.add_argument("--factor", type=float, default=1.02, help="masquerade: engine speed factor")
    p.add_argument("--rate", type=float, default=10000.0, help="flood: frames/s")
    p.add_argument("--at", type=float, default=0.0, help="flood: seconds before it begins")
    p.add_argument("--seconds", type=float, default=3600.0, help="how long it runs")
    args = p.parse_args(argv)
    stopping = []
    signal.signal(signal.SIGTERM, lambda *a: stopping.append(1))
    signal.signal(signal.SIGINT, lambda *a: stopping.append(1))
    db = dbc.load()
    bus = open_bus(args)
    try:
        _emit({"event": "ready", "what": args.what})
        if args.what == "masquerade":
            out = masquerade(bus, db, args.factor, args.seconds, lambda: bool(stopping))
        else:
            out = flood(bus, db, args.rate, args.at, args.seconds, lambda: bool(stopping))
    finally:
        bus.shutdown()
    _emit({"event": "done", **out})
    return 0


if __name__ == "__main__":
    sys.exit(main())
