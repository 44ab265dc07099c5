"""tools.bench section `flood`: the ECU under a valid-CRC flood, with real processes (issue 17).

Plant, ECU and a flooding node (tools.rig.attack flood: EngineData with valid CRCs and
consecutive counters, engine at rest) on one fresh udp_multicast group.  The flood begins once
the plant runs (before its first start) and lasts until the plant is done.  Figures: the tick
overruns (all, and those whose tick's own CPU fitted a period: the OS ran something else,
"starved"), the plant's starts against the ECU's reports, how many were learned (none should:
a start during a flood is not trusted), the frames shed, the flood's actual rate.
"""
from __future__ import annotations

import time

from tools.rig.procs import Proc, bus_args, unique_group


def flood_run(rate: float = 10000.0, starts: int = 3, idle_s: float = 0.8) -> dict:
    group = unique_group()
    bus = bus_args("udp_multicast", group)
    procs = []
    try:
        ecu = Proc("ecu", ["ecu", *bus])
        procs.append(ecu)
        ecu.wait_for("ready", 60)
        plant = Proc("plant", ["plant", *bus, "--starts", str(starts), "--idle", str(idle_s),
                               "--initial-rest", "3.0"])
        procs.append(plant)
        plant.wait_for("ready", 60)
        attack = Proc("attack", ["tools.rig.attack", "flood", *bus, "--rate", str(rate), "--at", "0.5"])
        procs.append(attack)
        attack.wait_for("ready", 60)
        done = plant.wait_for("done", 60 + starts * 10)
        time.sleep(0.5)
        attack.stop()
        ecu.stop()
        sent = (attack.of_kind("done") or [{}])[-1]
        s = (ecu.of_kind("stopped") or [{}])[-1]
        reports = ecu.of_kind("report")
        frames = s.get("frames", {})
        overruns, starved = s.get("overruns"), s.get("overruns_starved")
        return {"target_rate": rate, "flood_sent": sent.get("sent"), "flood_rate": sent.get("rate"),
                "flood_late_slots": sent.get("late_slots"),
                "plant_starts": len(plant.of_kind("start_begun")), "plant_late_cycles": done.get("late_cycles"),
                "reports": len(reports), "learned": sum(bool(r.get("params_accepted")) for r in reports),
                "aborted": len(ecu.of_kind("start_aborted")),
                "faults": sorted({f["fault"] for f in ecu.of_kind("fault")}),
                "shed": frames.get("rejected", {}).get("flood"), "accepted": frames.get("accepted"),
                "ticks": s.get("ticks"), "overruns": overruns, "overruns_starved": starved,
                "overruns_not_starved": None if overruns is None else overruns - (starved or 0),
                "tick_cpu_ms_p99": s.get("tick_cpu_ms_p99"), "tick_cpu_ms_max": s.get("tick_cpu_ms_max"),
                "tick_ms_p99": s.get("tick_ms_p99")}
    finally:
        for p in procs:
            p.stop()


if __name__ == "__main__":
    import json
    import sys
    print(json.dumps(flood_run(float(sys.argv[1]) if len(sys.argv) > 1 else 10000.0), indent=1))
