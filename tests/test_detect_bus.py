"""Detect, don't follow (issue 17, point 1), with real processes on the real bus: plant, ECU and a
hostile node (tools.rig.attack) or a second plant, each an OS process on a private udp_multicast
group (tests/conftest.py: live).  No timing assertions: the overruns are printed (tools.bench's
flood section reports them); what is asserted is what the ECU said and sent."""
from __future__ import annotations

import json
import time

from dbc import EcuState, FaultFlag
from ecu.store import Store



def _flags(live):
    return [(int(v["FaultFlags"]), int(v["EcuState"])) for _, v in live.frames["EcuStatus"]]


def test_masquerader_on_the_bus_raises_input_conflict_and_nothing_is_stored(live, tmp_path):
    """The issue's finding: for each real EngineData (counter c) a copy with c+1, valid CRC and
    engine speed ×1.02 at once.  Was: every start accepted and stored with i 2.0588.  Now: an
    InputConflict fault line, bit 9 and EcuState FAULT on EcuStatus, no start learned or stored."""
    store = tmp_path / "store.db"
    ecu = live.ecu("--store", str(store), "--max-starts", "2")
    attacker = live.spawn("tools.rig.attack", "masquerade")
    attacker.wait_for("ready", 30)
    live.spawn("plant", "--initial-rest", "0.5", "--starts", "2", "--idle", "0.5")
    reports = [ecu.wait_for("report", 40), ecu.wait_for("report", 40, predicate=lambda e: e["start_id"] == 2)]
    assert ecu.wait(10) == 0
    faults = [e["fault"] for e in ecu.of_kind("fault")]
    assert "EngineData input conflict" in faults, faults
    for r in reports:
        assert not r["params_accepted"], r
        assert any("input conflict" in why for why in r["reasons"]), r["reasons"]
    with Store(store) as saved:
        assert saved.learned is None and saved.starts() and not saved.starts("accepted")
    flagged = [(f, s) for f, s in _flags(live) if f & FaultFlag.INPUT_CONFLICT]
    assert flagged and all(s == EcuState.FAULT for _, s in flagged)


def test_second_plant_on_the_bus_is_flagged(live, tmp_path):
    """Two senders: a second plant with a stiffer damper on the same group.  Was: the ECU followed
    whichever came first, nothing flagged.  Now: InputConflict, and no start learned."""
    stiff = tmp_path / "stiff.json"
    stiff.write_text(json.dumps({"drivetrain": {"K23_stage1": 2200.0, "K23_stage2": 2500.0}}))
    ecu = live.ecu()
    live.spawn("plant", "--initial-rest", "0.5", "--starts", "2", "--idle", "0.5")
    live.spawn("plant#2", "--initial-rest", "0.53", "--starts", "2", "--idle", "0.5", "--params", str(stiff))
    ecu.wait_for("fault", 30, predicate=lambda e: "input conflict" in e["fault"])
    time.sleep(8.0)
    ecu.stop()
    assert not any(r["params_accepted"] for r in ecu.of_kind("report")), ecu.of_kind("report")
    assert any(f & FaultFlag.INPUT_CONFLICT for f, _ in _flags(live))


def test_valid_crc_flood_on_the_bus_is_shed_and_every_start_reported(live):
    """10k frames/s of EngineData with valid CRCs and consecutive counters (engine at rest) from
    before the first start to the end.  Was (74k/s): no start reported, 31 aborted, ticks overran.
    Now: InputFlood, the flood shed, both starts of the real plant reported, neither learned."""
    ecu = live.ecu()
    plant = live.spawn("plant", "--initial-rest", "3.0", "--starts", "2", "--idle", "0.8")
    plant.wait_for("ready", 30)
    flood = live.spawn("tools.rig.attack", "flood", "--rate", "10000", "--at", "0.5")
    flood.wait_for("ready", 30)
    plant.wait_for("done", 60)
    time.sleep(0.5)
    flood.stop()
    ecu.stop()
    stopped = ecu.of_kind("stopped")[-1]
    sent = flood.of_kind("done")[-1]["sent"]
    print(f"\nflood sent {sent}, ECU shed {stopped['frames']['rejected'].get('flood')}, ticks {stopped['ticks']}, "
          f"overruns {stopped['overruns']} (starved {stopped['overruns_starved']}), "
          f"tick CPU p99/max {stopped['tick_cpu_ms_p99']:.1f}/{stopped['tick_cpu_ms_max']:.1f} ms")
    assert "EngineData input flood" in [e["fault"] for e in ecu.of_kind("fault")]
    reports = ecu.of_kind("report")
    assert len(reports) == 2 and not ecu.of_kind("start_aborted"), (reports, ecu.of_kind("start_aborted"))
    assert not any(r["params_accepted"] for r in reports)
    assert any("input flood" in why for r in reports for why in r["reasons"])
    assert stopped["frames"]["rejected"]["flood"] >= 0.9 * sent
    assert any(f & FaultFlag.INPUT_FLOOD for f, _ in _flags(live))
