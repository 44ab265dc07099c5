"""Reliability, in-process on the frames' own clock (no bus, no processes): the ECU service
replayed over the real plant's frames — starts that give no result and why, input timeouts and
gaps, malformed datagrams.  The bus-level versions of these faults are in test_reliability.py.
"""
from __future__ import annotations

import json
import can
import pytest

import dbc
from dbc import FaultFlag
from tools.rig.replay_bus import ReplayBus, drive

CYCLE_MS, TICK_MS = 10.0, 20.0


# ---- starts that give no result, in-process on the frames' clock ------------------------------

def replay(frames, tick_s=0.02, tail_s=0.2):
    """The ECU service over frames on their own clock: (events, sent frames, service)."""
    from ecu.pipeline import EcuPipeline
    from ecu.service import EcuService

    bus, events = ReplayBus(), []
    svc = EcuService(bus, EcuPipeline(), emit=events.append)
    drive(svc, bus, frames, tick_s, int(tail_s / tick_s) + 1)
    return events, bus.sent, svc


def plant_frames(tmp_path, scenario=None, drivetrain=None, starts=1):
    """Frames of the real plant with a parameter file (written and loaded as `--params` does)."""
    from plant.can_front import FrameEncoder
    from plant.params import load_params
    from plant.simulate import simulate

    path = tmp_path / "plant.json"
    path.write_text(json.dumps({"scenario": scenario or {}, "drivetrain": drivetrain or {}}))
    enc = FrameEncoder(dbc.load())
    return [m for s in simulate(load_params(path), starts=starts, idle_s=0.3, initial_rest_s=0.2)
            for m in enc.encode(s)]


RESULT_IDS = {0x210, 0x211, 0x212, 0x213}


@pytest.mark.parametrize("name,scenario,reason", [
    ("too short", {"ramp_time_s": 0.05}, "too short"),
    ("stall", {"drag_viscous_nms": 5.0, "idle_kp": 0.0, "idle_ki": 0.0}, ""),
])
def test_failed_starts_give_no_result_and_a_reason(tmp_path, name, scenario, reason):
    events, sent, _ = replay(plant_frames(tmp_path, scenario=scenario))
    aborted = [e for e in events if e["event"] == "start_aborted"]
    assert [e for e in events if e["event"] == "report"] == []
    assert aborted and all(e["reason"] for e in aborted) and reason in aborted[0]["reason"], aborted
    assert not {m.arbitration_id for m in sent} & RESULT_IDS
    print(f"\n{name}: {[e['reason'] for e in aborted]}")


@pytest.mark.parametrize("name,drivetrain", [
    ("mode below the range (4.6 Hz)", {"K23_stage1": 140.9602, "K23_stage2": 160.0}),
    ("mode above the range (45 Hz)", {"K23_stage1": 14096.0, "K23_stage2": 16000.0}),
])
def test_no_resonance_in_range_is_never_a_made_up_frequency(tmp_path, name, drivetrain):
    from plant.model import drivetrain_mode
    from plant.params import PlantParams, with_drivetrain

    f_true = drivetrain_mode(with_drivetrain(PlantParams(), **drivetrain).drivetrain).natural_frequency_hz
    events, sent, _ = replay(plant_frames(tmp_path, drivetrain=drivetrain))
    [report] = [e for e in events if e["event"] == "report"]
    print(f"\n{name}: true mode {f_true:.2f} Hz; reasons {report['reasons']}; "
          f"resonance {report['resonance_frequency_hz']}")
    assert report["resonance_frequency_hz"] is None
    assert any(r.startswith("no resonance:") for r in report["reasons"])
    assert not {m.arbitration_id for m in sent} & {0x210, 0x211}      # no EcuResonance(Band)
    if report["natural_frequency_hz"] is not None:                    # learned, so measured: near the truth
        assert abs(report["natural_frequency_hz"] / f_true - 1) < 0.1


def test_input_timeout_on_the_replayed_clock(tmp_path):
    """The frames stop mid-start (a plant cut off): the fault comes at the first tick after
    3 silent input cycles, the start is aborted, no result frames are sent."""
    frames = plant_frames(tmp_path)
    begun = next(m.timestamp for m in frames if m.arbitration_id == 0x101 and m.data[4] | m.data[5]) + 0.3
    events, sent, svc = replay([m for m in frames if m.timestamp < begun])
    faults = [e for e in events if e["event"] == "fault"]
    assert {e["fault"] for e in faults} == {"EngineData timeout", "IsgData timeout"}
    assert all(3 * CYCLE_MS < e["silent_ms"] <= 3 * CYCLE_MS + TICK_MS for e in faults), faults
    assert [e["event"] for e in events if e["event"] in ("start_aborted", "report")] == ["start_aborted"]
    assert not {m.arbitration_id for m in sent} & RESULT_IDS
    assert svc.fault_flags() & FaultFlag.START_ABORTED


@pytest.mark.parametrize("gap_cycles, bridged", [(5, True), (12, False)])
def test_input_gap_mid_start_is_bridged_or_aborts(tmp_path, gap_cycles, bridged):
    """Both inputs silent for a while during the crank: the timeout fault comes after 3 cycles
    either way; a gap the E2E counter can still count (5 cycles) is bridged and the start
    analysed with its parameters learned, a longer one (12 cycles: a restart) aborts it."""
    frames = plant_frames(tmp_path)
    t0 = next(m.timestamp for m in frames if m.arbitration_id == 0x101 and m.data[4] | m.data[5]) + 0.25
    cut = [m for m in frames if not (t0 <= m.timestamp < t0 + gap_cycles * CYCLE_MS / 1e3 - 1e-4)]
    events, sent, svc = replay(cut, tail_s=1.0)
    faults = [e for e in events if e["event"] == "fault"]
    outcome = [e for e in events if e["event"] in ("start_aborted", "report")]
    print("faults", [(e["fault"], e["silent_ms"]) for e in faults], "outcome", [(e["event"], e.get("reason")) for e in outcome])
    assert {e["fault"] for e in faults} == {"EngineData timeout", "IsgData timeout"}
    assert all(3 * CYCLE_MS < e["silent_ms"] <= 3 * CYCLE_MS + TICK_MS for e in faults), faults
    assert any(e["event"] == "fault_cleared" for e in events)
    if bridged:
        assert [e["event"] for e in outcome] == ["report"] and outcome[0]["params_accepted"], outcome
        assert {m.arbitration_id for m in sent} & RESULT_IDS
    else:
        assert outcome[0]["event"] == "start_aborted" and "timeout" in outcome[0]["reason"], outcome
        assert not {m.arbitration_id for m in sent} & RESULT_IDS


def test_malformed_datagrams_are_counted_not_fatal():
    """A bus whose recv raises (a udp_multicast datagram that is not a CAN frame): counted as
    malformed, the tick goes on."""
    from ecu.pipeline import EcuPipeline
    from ecu.service import EcuService

    class Junk(ReplayBus):
        def __init__(self):
            super().__init__()
            self.bad = 3

        def recv(self, timeout=None):
            if self.bad:
                self.bad -= 1
                raise can.CanOperationError("could not unpack received message")
            return super().recv(timeout)

    bus = Junk()
    svc = EcuService(bus, EcuPipeline(), emit=lambda e: None)
    svc.tick(0.0)
    assert svc.decoder.rejected["malformed"] == 3 and svc.recv_errors == 3
    assert [m.arbitration_id for m in bus.sent][:1] == [0x200]
