"""Detect, don't follow (issue 17, point 1): each finding of the issue as a test, in-process on the
frames' own clock (the ECU service over the real plant's frames, tools.rig.replay_bus; seeded).
The same attacks with real processes on the real bus: test_detect_bus.py."""
from __future__ import annotations

import json
import random

import can
import pytest

import dbc
from dbc import EcuState, FaultFlag, e2e
from ecu.input_guard import FLOOD_BURST
from ecu.pipeline import EcuPipeline, StartReport
from ecu.plausibility import Plausibility, jump_reason
from ecu.service import EcuService
from ecu.store import Store
from tools.rig.replay_bus import ReplayBus, drive

DB = dbc.load()
ENG = DB.get_message_by_name(dbc.ENGINE_DATA).frame_id
STATUS = DB.get_message_by_name(dbc.ECU_STATUS).frame_id
TRUE_RATIO = 2.1


def plant_frames(tmp_path, drivetrain=None, starts=2, name="plant.json"):
    from plant.can_front import FrameEncoder
    from plant.params import load_params
    from plant.simulate import simulate

    path = tmp_path / name
    path.write_text(json.dumps({"drivetrain": drivetrain or {}}))
    enc = FrameEncoder(DB)
    return [m for s in simulate(load_params(path), starts=starts, idle_s=0.3, initial_rest_s=0.2)
            for m in enc.encode(s)]


def reframe(msg, t, counter=None, **values):
    """A copy of an input frame at `t` with another counter and/or values, its CRC valid."""
    fields = DB.decode_message(msg.arbitration_id, bytes(msg.data), decode_choices=False)
    fields.update(values)
    if counter is not None:
        fields[dbc.ALIVE_COUNTER] = counter
    fields[dbc.CRC] = 0
    data = e2e.protect(msg.arbitration_id, DB.encode_message(msg.arbitration_id, fields))
    return can.Message(timestamp=t, arbitration_id=msg.arbitration_id, is_extended_id=False, data=data)


def masquerade(frames, factor=1.02):
    """The issue's attacker: after each real EngineData (counter c), at once a copy with c+1,
    engine speed × factor and a valid CRC."""
    out = []
    for m in frames:
        out.append(m)
        if m.arbitration_id == ENG:
            speed = DB.decode_message(ENG, bytes(m.data))["EngineSpeed"]
            out.append(reframe(m, m.timestamp + 5e-5, e2e.next_counter(m.data[1] & 0x0F),
                               EngineSpeed=max(-4096.0, min(4095.0, speed * factor))))
    return out


def flood(frames, rate, t0, t1):
    """Valid-CRC EngineData at `rate` frames/s, consecutive counters, engine at rest."""
    template = next(m for m in frames if m.arbitration_id == ENG)
    n = int((t1 - t0) * rate)
    fakes = [reframe(template, t0 + k / rate, k % 15, EngineSpeed=0.0, FuelInjection=0) for k in range(15)]
    extra = [can.Message(timestamp=t0 + k / rate, arbitration_id=ENG, is_extended_id=False,
                         data=fakes[k % 15].data) for k in range(n)]
    return sorted(frames + extra, key=lambda m: m.timestamp), n


def replay(frames, tmp_path=None, tick_s=0.02, tail_s=0.3, pipeline=None):
    """The ECU service over frames on their own clock: (events, EcuStatus values sent, service)."""
    bus, events = ReplayBus(), []
    store = Store(tmp_path / "store.db") if tmp_path is not None else None
    if store is not None:
        store.load()
    svc = EcuService(bus, pipeline or EcuPipeline(), store=store, emit=events.append)
    drive(svc, bus, frames, tick_s, int(tail_s / tick_s) + 1)
    status = [DB.decode_message(STATUS, m.data, decode_choices=False) for m in bus.sent if m.arbitration_id == STATUS]
    return events, status, svc


def kind(events, name):
    return [e for e in events if e["event"] == name]


def test_masquerader_with_valid_crcs_is_a_conflict_and_nothing_is_learned(tmp_path):
    """Counter c+1 copies with valid CRCs and engine speed ×1.02: InputConflict (bit 9), a fault
    line, EcuState FAULT while it lasts; both starts reported, neither learned nor stored."""
    events, status, svc = replay(masquerade(plant_frames(tmp_path)), tmp_path)
    faults = [e["fault"] for e in kind(events, "fault")]
    assert "EngineData input conflict" in faults, faults
    reports = kind(events, "report")
    assert len(reports) == 2
    for r in reports:
        assert not r["params_accepted"], r["reasons"]
        assert any("EngineData input conflict" in why for why in r["reasons"]), r["reasons"]
    assert svc.pipeline.model_source == "nominal"          # the ESKF never switched to a learned set
    assert svc.store.learned is None
    assert [bool(h["params_accepted"]) for h in svc.store.starts() if h["status"] != "aborted"] == [False, False]
    flagged = [s for s in status if int(s["FaultFlags"]) & FaultFlag.INPUT_CONFLICT]
    assert flagged and all(int(s["EcuState"]) == EcuState.FAULT for s in flagged)


def test_two_senders_on_the_same_ids_are_flagged(tmp_path):
    """A second plant with a stiffer damper on the same bus (its counters 5 ahead, 3 ms later):
    InputConflict on both inputs, no start learned."""
    real = plant_frames(tmp_path)
    other = [reframe(m, m.timestamp + 0.003, ((m.data[1] & 0x0F) + 5) % 15)
             for m in plant_frames(tmp_path, {"K23_stage1": 2200.0, "K23_stage2": 2500.0}, name="stiff.json")
             if m.arbitration_id in (ENG, ENG + 1)]
    events, status, _ = replay(sorted(real + other, key=lambda m: m.timestamp))
    faults = {e["fault"] for e in kind(events, "fault")}
    assert {"EngineData input conflict", "IsgData input conflict"} <= faults, faults
    assert all(not r["params_accepted"] for r in kind(events, "report"))
    assert any(int(s["FaultFlags"]) & FaultFlag.INPUT_CONFLICT for s in status)


def test_bus_duplicates_and_one_honest_sender_raise_nothing(tmp_path):
    """What one honest sender's frames look like after a lossy, duplicating bus (8 % identical
    copies, 5 % lost, seeded) is not a conflict: no fault, both starts learned."""
    rnd = random.Random(17)
    frames = []
    for m in plant_frames(tmp_path):
        if m.arbitration_id in (ENG, ENG + 1) and rnd.random() < 0.05:
            continue
        frames.append(m)
        if m.arbitration_id in (ENG, ENG + 1) and rnd.random() < 0.08:
            frames.append(can.Message(timestamp=m.timestamp + 1e-5, arbitration_id=m.arbitration_id,
                                      is_extended_id=False, data=m.data))
    events, status, svc = replay(frames)
    assert not [e for e in kind(events, "fault") if "input" in e["fault"]], kind(events, "fault")
    assert [r["params_accepted"] for r in kind(events, "report")] == [True, True]
    assert not any(int(s["FaultFlags"]) & (FaultFlag.INPUT_CONFLICT | FaultFlag.INPUT_FLOOD) for s in status)


def test_valid_crc_flood_is_shed_and_the_starts_are_still_reported(tmp_path):
    """10k frames/s of valid-CRC EngineData (consecutive counters, engine at rest) from before the
    first start to the end: InputFlood (bit 10), the flood shed (counted), both starts reported
    from the real frames (resonance as without the flood), neither learned."""
    real = plant_frames(tmp_path)
    clean_events, _, _ = replay(real)
    clean = kind(clean_events, "report")
    frames, n = flood(real, 10000.0, 0.1, real[-1].timestamp)
    events, status, svc = replay(frames, tmp_path)
    faults = [e["fault"] for e in kind(events, "fault")]
    assert "EngineData input flood" in faults, faults
    reports = kind(events, "report")
    assert len(reports) == len(clean) == 2
    for r, c in zip(reports, clean):
        assert not r["params_accepted"] and any("input flood" in why for why in r["reasons"]), r["reasons"]
        assert r["resonance_frequency_hz"] == pytest.approx(c["resonance_frequency_hz"], rel=0.02)
    rejected = svc.decoder.rejected
    # (the flood's first few frames, before it was seen, are taken or rejected by their counter)
    assert rejected["flood"] >= 0.99 * n and svc.decoder.counts["accepted"] <= len(real) * 2 / 3 + FLOOD_BURST + 30
    assert not kind(events, "start_aborted")
    assert any(int(s["FaultFlags"]) & FaultFlag.INPUT_FLOOD for s in status)
    assert svc.store.learned is None and not svc.store.starts("accepted")


def _pipeline_reports(model, starts=1, history=(), **pipeline):
    """The pipeline over simulated starts of the default plant (seeded with `history`)."""
    import numpy as np

    from ecu.frames import RAD_S_PER_RPM
    from ecu.sample import Sample
    from plant.params import PlantParams
    from plant.simulate import simulate

    pipe = EcuPipeline(model=model, cycle_s=0.01, **pipeline)
    pipe.seed_history(history)
    q = lambda v, r: float(np.round(v / r) * r)
    out = []
    for k, s in enumerate(simulate(PlantParams(), starts=starts, idle_s=0.4)):
        out += pipe.feed(Sample(s.t, 0.01, q(s.engine_speed_rpm, 0.125) * RAD_S_PER_RPM,
                                q(s.isg_speed_rpm, 0.125) * RAD_S_PER_RPM, q(s.isg_torque_nm, 0.05),
                                s.fuel_injection, k))
    return [e for e in out if isinstance(e, StartReport)], pipe


def test_learned_gear_ratio_off_the_design_value_is_quarantined():
    """i is a design datum: with the nominal i 0.5 % off, the learned (true) i is 0.5 % off it and
    rejected with its reason, the model kept; 0.2 % off is accepted."""
    from ecu.model import DrivetrainModel

    [off], pipe = _pipeline_reports(DrivetrainModel(gear_ratio=TRUE_RATIO * 1.005))
    lr = off.analysis.learning
    assert not lr.accepted and lr.reason.startswith("gear ratio 2.1") and "design value" in lr.reason
    assert lr.gear_ratio == pytest.approx(TRUE_RATIO, rel=1e-3)
    assert any("gear ratio" in why for why in off.analysis.reasons)
    assert pipe.model.gear_ratio == pytest.approx(TRUE_RATIO * 1.005) and pipe.learned_history == []
    [near], _ = _pipeline_reports(DrivetrainModel(gear_ratio=TRUE_RATIO * 1.002))
    assert near.analysis.learning.accepted, near.analysis.reasons


def test_start_to_start_jump_beyond_the_history_is_quarantined():
    """After five accepted starts of a drivetrain whose Keq was 20 % higher (1 % scatter), this
    drivetrain's first start is a jump of many σ: rejected with its reason; against its own
    history (0.5 % scatter) it is accepted and joins the history."""
    from ecu.model import DrivetrainModel

    rnd = random.Random(5)
    truth = {"keq": 1585.0, "gear_ratio": TRUE_RATIO, "inertia_isg": 0.0876, "inertia_ice": 0.38}

    def history(keq_factor, scatter):
        return [{k: v * (keq_factor if k == "keq" else 1.0) * (1 + rnd.gauss(0, scatter)) for k, v in truth.items()}
                for _ in range(5)]

    [alone], _ = _pipeline_reports(DrivetrainModel())
    lr = alone.analysis.learning
    assert lr.accepted, alone.analysis.reasons
    [jump], pipe = _pipeline_reports(DrivetrainModel(), history=history(1.2, 0.01))
    why = jump.analysis.learning.reason
    assert not jump.analysis.learning.accepted and why.startswith("keq") and "jumped -1" in why, why
    assert "quarantined" in why and any("jumped" in r for r in jump.analysis.reasons)
    assert len(pipe.learned_history) == 5 and pipe.model_source == "nominal"
    # against a history of its own values the same start is accepted and joins it
    [ok], pipe = _pipeline_reports(DrivetrainModel(), history=history(1.0, 0.005))
    assert ok.analysis.learning.accepted, ok.analysis.reasons
    assert len(pipe.learned_history) == 6
    assert jump_reason(lr.params(), lr.std_errors, history(1.0, 0.005)[:4], Plausibility()) is None  # < 5: not checked


def test_honest_noisy_starts_stay_learned_with_the_quarantine_on():
    """The project's own plant, honest data: 15 drivetrains × 7 noisy starts in one pipeline each
    (the start-to-start check applies from the 6th), the ECU's plausibility rules on: every start
    learned.  (15 × 20 gave 300/300 when this was written.)"""
    from dataclasses import replace

    from tools.paper import experiments as ex

    rejected = []
    for k, params in enumerate(ex.sweep_drivetrains()):
        for r in ex.run_starts(params, starts=7, disturbances=replace(ex.NOISE, seed=k), plausibility=Plausibility()):
            if not r.report.analysis.learning.accepted:
                rejected.append((k, r.report.start_id, r.report.analysis.learning.reason))
    assert not rejected, rejected


def test_a_real_change_is_learned_once_consecutive_starts_confirm_it():
    """A drivetrain that really changed (history: a Keq 20 % higher) is quarantined twice, then the
    third consecutive start that agrees confirms the new level: learned, the history replaced."""
    from ecu.model import DrivetrainModel

    old = [{"keq": 1585.0 * 1.2 * (1 + 0.01 * k), "gear_ratio": TRUE_RATIO, "inertia_isg": 0.0876,
            "inertia_ice": 0.38} for k in (-2, -1, 0, 1, 2)]
    reports, pipe = _pipeline_reports(DrivetrainModel(), starts=3, history=old)
    accepted = [r.analysis.learning.accepted for r in reports]
    assert accepted == [False, False, True], [r.analysis.reasons for r in reports]
    assert any("new level confirmed by 3" in why for why in reports[2].analysis.reasons)
    assert len(pipe.learned_history) == 3 and pipe.jumped == []
    assert pipe.learned_history[-1]["keq"] == pytest.approx(1585.0, rel=0.02)
