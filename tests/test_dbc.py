"""Tests of the CAN contract package ``dbc`` (pure, fast)."""

import math
import subprocess
import sys

import cantools
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import dbc
from dbc import codec, e2e
from dbc.e2e import E2EStatus

# name: (frame_id, cycle_ms or None, sender, {signal: (start, length, signed, scale, min, max, unit)})
U, S = False, True
CONTRACT = {
    "EngineData": (0x100, 10, "PLANT", {
        "Crc": (0, 8, U, 1, 0, 255, ""),
        "AliveCounter": (8, 4, U, 1, 0, 14, ""),
        "FuelInjection": (12, 1, U, 1, 0, 1, ""),
        "EngineSpeed": (16, 17, S, 0.125, -8192, 8191.875, "rpm")}),  # signed: directional crank sensor
    "IsgData": (0x101, 10, "PLANT", {
        "Crc": (0, 8, U, 1, 0, 255, ""),
        "AliveCounter": (8, 4, U, 1, 0, 14, ""),
        "IsgSpeed": (16, 17, S, 0.125, -8192, 8191.875, "rpm"),
        "IsgTorque": (33, 16, S, 0.05, -1638.4, 1638.35, "Nm")}),
    "PlantTruth": (0x1F0, 10, "PLANT", {
        "DamperTorqueTrue": (0, 16, S, 0.05, -1638.4, 1638.35, "Nm"),
        "EngineTorqueTrue": (16, 16, S, 0.05, -1638.4, 1638.35, "Nm"),
        "StartId": (32, 16, U, 1, 0, 65535, ""),
        "DamperTwistTrue": (48, 16, S, 0.0001, -3.2768, 3.2767, "rad")}),
    "EcuTorqueEstimate": (0x200, 20, "ECU", {
        "DamperTorqueEst": (0, 16, S, 0.05, -1638.4, 1638.35, "Nm"),
        "DisturbanceEst": (16, 16, S, 0.05, -1638.4, 1638.35, "Nm"),
        "AliveCounter": (32, 4, U, 1, 0, 14, ""),
        "EstimateValid": (36, 1, U, 1, 0, 1, "")}),
    "EcuResonance": (0x210, None, "ECU", {
        "ResonanceFrequency": (0, 16, U, 0.001, 0, 65.535, "Hz"),
        "ResonanceAmplitude": (16, 16, U, 0.05, 0, 3276.75, "Nm"),
        "NaturalFrequency": (32, 16, U, 0.001, 0, 65.535, "Hz"),
        "DampingRatio": (48, 10, U, 0.001, 0, 1.023, ""),
        "StartId": (58, 6, U, 1, 0, 63, "")}),
    "EcuResonanceBand": (0x211, None, "ECU", {
        "FrequencyBandLow": (0, 16, U, 0.001, 0, 65.535, "Hz"),
        "FrequencyBandHigh": (16, 16, U, 0.001, 0, 65.535, "Hz"),
        "StartId": (32, 6, U, 1, 0, 63, "")}),
    "EcuLearnedParams1": (0x212, None, "ECU", {
        "Keq": (0, 24, U, 0.1, 0, 1677721.5, "Nm/rad"),
        "GearRatio": (24, 16, U, 0.0001, 0, 6.5535, ""),
        "StartId": (40, 6, U, 1, 0, 63, ""),
        "ParamsAccepted": (46, 1, U, 1, 0, 1, "")}),
    "EcuLearnedParams2": (0x213, None, "ECU", {
        "InertiaIsg": (0, 24, U, 0.00001, 0, 167.77215, "kg.m2"),
        "InertiaIce": (24, 24, U, 0.00001, 0, 167.77215, "kg.m2"),
        "StartId": (48, 6, U, 1, 0, 63, "")}),
    "EcuStatus": (0x220, 100, "ECU", {
        "EcuState": (0, 4, U, 1, 0, 4, ""),
        "FaultFlags": (4, 16, U, 1, 0, 65535, ""),
        "RejectedFrames": (20, 16, U, 1, 0, 65535, ""),
        "TickOverruns": (36, 16, U, 1, 0, 65535, ""),
        "AliveCounter": (52, 4, U, 1, 0, 14, ""),
        "StartsReported": (56, 8, U, 1, 0, 255, "")}),
}

CHOICES = {
    ("EngineData", "FuelInjection"): {0: "Off", 1: "On"},
    ("EcuTorqueEstimate", "EstimateValid"): {0: "Invalid", 1: "Valid"},
    ("EcuLearnedParams1", "ParamsAccepted"): {0: "Rejected", 1: "Accepted"},
    ("EcuStatus", "EcuState"): {0: "WaitingForStart", 1: "StartInProgress", 2: "Analysing",
                                3: "Reported", 4: "Fault"},
}


@pytest.fixture(scope="module")
def db():
    return dbc.load()


# --- DBC file -----------------------------------------------------------------

def test_strict_load_and_cache():
    db = cantools.database.load_file(str(dbc.DBC_PATH), strict=True)
    assert {n.name for n in db.nodes} == {"PLANT", "ECU"}
    assert dbc.load() is dbc.load()
    assert dbc.load(dbc.DBC_PATH) is not dbc.load()


@pytest.mark.parametrize("name", CONTRACT)
def test_message_layout(db, name):
    frame_id, cycle_ms, sender, signals = CONTRACT[name]
    msg = db.get_message_by_name(name)
    assert (msg.frame_id, msg.length, msg.is_extended_frame) == (frame_id, 8, False)
    assert msg.senders == [sender]
    assert msg.comment
    assert {s.name for s in msg.signals} == set(signals)
    assert set(dbc.CONTRACT[name]) == set(signals)
    for sig in msg.signals:
        start, length, signed, scale, lo, hi, unit = signals[sig.name]
        assert (sig.start, sig.length, sig.is_signed) == (start, length, signed), sig.name
        assert sig.byte_order == "little_endian"
        assert sig.scale <= scale and sig.scale == pytest.approx(scale), sig.name
        assert sig.offset == 0
        assert (sig.minimum, sig.maximum) == (pytest.approx(lo), pytest.approx(hi)), sig.name
        assert (sig.unit or "") == unit, sig.name
        assert sig.comment, sig.name
        assert sig.receivers == (["ECU"] if sender == "PLANT" else [])


@pytest.mark.parametrize("name", CONTRACT)
def test_cycle_times(db, name):
    cycle_ms = CONTRACT[name][1]
    assert db.get_message_by_name(name).cycle_time == cycle_ms
    expected = None if cycle_ms is None else cycle_ms / 1000.0
    assert dbc.cycle_time_s(db, name) == expected
    assert "GenMsgCycleTime" in db.dbc.attribute_definitions


def test_e2e_comment_and_constants(db):
    assert dbc.E2E_MESSAGES == (dbc.ENGINE_DATA, dbc.ISG_DATA)
    for name in dbc.E2E_MESSAGES:
        assert "AUTOSAR E2E Profile 1" in db.get_message_by_name(name).comment
    names = [dbc.ENGINE_DATA, dbc.ISG_DATA, dbc.PLANT_TRUTH, dbc.ECU_TORQUE_ESTIMATE,
             dbc.ECU_RESONANCE, dbc.ECU_RESONANCE_BAND, dbc.ECU_LEARNED_PARAMS_1,
             dbc.ECU_LEARNED_PARAMS_2, dbc.ECU_STATUS]
    assert sorted(names) == sorted(CONTRACT)
    with pytest.raises(dbc.DbcError, match="NoSuchMessage"):
        dbc.cycle_time_s(db, "NoSuchMessage")


def test_value_tables_and_enums(db):
    for (msg, sig), table in CHOICES.items():
        choices = db.get_message_by_name(msg).get_signal_by_name(sig).choices
        assert {int(k): str(v) for k, v in choices.items()} == table
    assert [e.value for e in dbc.EcuState] == list(CHOICES[("EcuStatus", "EcuState")])
    assert dbc.EcuState.FAULT == 4
    comment = db.get_message_by_name("EcuStatus").get_signal_by_name("FaultFlags").comment
    bits = ["EngineDataTimeout", "IsgDataTimeout", "E2eError", "StartAborted",
            "LearningRejected", "StoreError", "NoResonance", "InputRange", "InputFramesLost",
            "InputConflict", "InputFlood"]
    for bit, word in enumerate(bits):
        assert f"bit {bit} {word}" in comment
    flags = [f for f in dbc.FaultFlag if f]
    assert [f.value for f in flags] == [1 << b for b in range(11)]
    assert "bits 11..15 reserved" in comment
    assert dbc.FaultFlag.E2E_ERROR | dbc.FaultFlag.INPUT_RANGE == 0x84


def test_cantools_dump():
    res = subprocess.run([sys.executable, "-m", "cantools", "dump", str(dbc.DBC_PATH)],
                         capture_output=True, text=True, timeout=60)
    assert res.returncode == 0, res.stderr
    for name in CONTRACT:
        assert f"Name:           {name}" in res.stdout


# --- encode / decode round trip ------------------------------------------------

@pytest.mark.parametrize("name", CONTRACT)
@settings(max_examples=40, deadline=None)
@given(data=st.data())
def test_round_trip_on_grid(db, name, data):
    msg = db.get_message_by_name(name)
    values = {}
    for sig_name, (_, _, _, scale, lo, hi, _) in CONTRACT[name][3].items():
        raw = data.draw(st.integers(round(lo / scale), round(hi / scale)), label=sig_name)
        values[sig_name] = raw * scale
    frame = msg.encode(values, scaling=True, strict=True)
    assert codec.decode(db, msg.frame_id, frame) == values


def test_protected_encoder(db):
    enc = codec.ProtectedEncoder(db, dbc.ENGINE_DATA)
    assert enc.is_e2e
    check = e2e.CounterCheck()
    for i in range(20):
        frame = enc.encode({"FuelInjection": 1, "EngineSpeed": 812.5})
        assert e2e.check_crc(0x100, frame)
        out = codec.decode(db, 0x100, frame)
        assert out["AliveCounter"] == i % 15 == frame[1] & 0x0F
        assert out["EngineSpeed"] == 812.5 and out["FuelInjection"] == 1
        assert check.check(out["AliveCounter"]) == (E2EStatus.INITIAL if i == 0 else E2EStatus.OK)
    # explicit counter (fault injection) is used once and does not advance the sequence
    frame = enc.encode({"FuelInjection": 0, "EngineSpeed": 0, "AliveCounter": 7})
    assert frame[1] & 0x0F == 7 and e2e.check_crc(0x100, frame)
    assert enc.encode({"FuelInjection": 0, "EngineSpeed": 0})[1] & 0x0F == 20 % 15


def test_plain_encoder_fills_counter(db):
    enc = codec.ProtectedEncoder(db, dbc.ECU_STATUS)
    assert not enc.is_e2e and enc.has_counter
    sig = dict(EcuState=int(dbc.EcuState.ANALYSING), FaultFlags=5, RejectedFrames=1,
               TickOverruns=0, StartsReported=3)
    counters = [codec.decode(db, 0x220, enc.encode(sig))["AliveCounter"] for _ in range(16)]
    assert counters == [i % 15 for i in range(16)]
    enc = codec.ProtectedEncoder(db, dbc.ECU_RESONANCE_BAND)
    assert not enc.has_counter
    frame = enc.encode({"FrequencyBandLow": 9.5, "FrequencyBandHigh": 12.25, "StartId": 63})
    assert codec.decode(db, 0x211, frame) == {"FrequencyBandLow": 9.5,
                                              "FrequencyBandHigh": 12.25, "StartId": 63}


def _project_and_foreign_messages():
    from pathlib import Path
    root = Path(__file__).resolve().parents[1]
    paths = sorted((root / "dbc").glob("*.dbc")) + sorted((root.parent / "shared" / "foreign-sim").glob("*.dbc"))
    return [m for p in paths for m in cantools.database.load_file(str(p), strict=False).messages]


@settings(max_examples=300, deadline=None)
@given(data=st.data())
def test_the_signal_writer_packs_what_cantools_packs(data):
    """codec.signal_writer: the bytes of cantools' encode(scaling=True, strict=True) wherever it
    returns any, over the project's DBCs (and the foreign simulator's beside it), for every set of values within the signals' DBC ranges;
    None (ProtectedEncoder then asks cantools, which decides and raises) for a value out of its
    range, not finite or missing."""
    messages = [m for m in _project_and_foreign_messages() if codec.signal_writer(m) is not None]
    assert len(messages) >= 10
    msg = data.draw(st.sampled_from(messages), label="message")
    values = {}
    for sig in msg.signals:
        lo = sig.minimum if sig.minimum is not None else -1e4
        hi = sig.maximum if sig.maximum is not None else 1e4
        span = hi - lo
        values[sig.name] = data.draw(st.one_of(
            st.floats(lo - 0.1 * span, hi + 0.1 * span), st.sampled_from([lo, hi, float("nan"), float("inf")]),
            st.integers(int(lo) - 1, int(hi) + 1)), label=sig.name)
    if data.draw(st.booleans(), label="drop one") and len(values) > 1:
        values.pop(next(iter(values)))
    try:
        expected = msg.encode(values, scaling=True, strict=True)
    except Exception:
        expected = None
    got = codec.signal_writer(msg)(values)
    assert got is None or got == expected       # None: ProtectedEncoder asks cantools
    inside = len(values) == len(msg.signals) and all(
        math.isfinite(v) and (s.minimum is None or v >= s.minimum) and (s.maximum is None or v <= s.maximum)
        for s, v in ((s, values[s.name]) for s in msg.signals))
    assert (got is not None) == inside or expected is None


def test_codec_errors(db):
    enc = codec.ProtectedEncoder(db, dbc.ENGINE_DATA)
    with pytest.raises(codec.EncodeError, match="EngineSpeed"):
        enc.encode({"FuelInjection": 1, "EngineSpeed": 9000.0})
    with pytest.raises(codec.EncodeError):
        enc.encode({"FuelInjection": 1})
    assert enc.counter == 0  # failed encodes do not consume a counter value
    with pytest.raises(codec.DecodeError, match="0x7FF"):
        codec.decode(db, 0x7FF, bytes(8))
    with pytest.raises(codec.DecodeError, match="0x100"):
        codec.decode(db, 0x100, bytes(3))
    with pytest.raises(dbc.DbcError, match="Nope"):
        codec.ProtectedEncoder(db, "Nope")


# --- E2E ------------------------------------------------------------------------

def test_crc_check_value():
    assert e2e.crc8_sae_j1850(b"123456789") == 0x4B
    assert e2e.crc8_sae_j1850(b"") == 0x00


def test_e2e_crc_covers_data_id_and_bytes_1_to_7():
    payload = bytes([0xAA, 0x03, 1, 2, 3, 4, 5, 6])
    def plain_crc8(data):  # bitwise CRC-8, poly 0x1D, init 0x00, no final XOR (E2E_P01 in effect)
        crc = 0
        for byte in data:
            crc ^= byte
            for _ in range(8):
                crc = ((crc << 1) ^ 0x1D) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
        return crc

    expected = plain_crc8(bytes([0x01, 0x01]) + payload[1:])
    assert e2e.e2e_crc(0x101, payload) == expected
    assert e2e.e2e_crc(0x101, payload) != e2e.e2e_crc(0x100, payload)
    assert e2e.e2e_crc(0x101, bytes([0x00]) + payload[1:]) == expected  # byte 0 excluded


@settings(max_examples=100, deadline=None)
@given(data_id=st.integers(0, 0x7FF), payload=st.binary(min_size=8, max_size=8),
       bit=st.integers(0, 63))
def test_protect_check_and_bit_flip(data_id, payload, bit):
    frame = e2e.protect(data_id, bytearray(payload))
    assert isinstance(frame, bytes) and frame[1:] == payload[1:]
    assert e2e.check_crc(data_id, frame)
    corrupted = bytearray(frame)
    corrupted[bit // 8] ^= 1 << (bit % 8)
    assert not e2e.check_crc(data_id, corrupted)


def test_check_crc_short_frame():
    assert not e2e.check_crc(0x100, b"\x00")


def test_next_counter():
    assert [e2e.next_counter(c) for c in (0, 13, 14)] == [1, 14, 0]


def test_counter_check_sequences():
    cc = e2e.CounterCheck()
    assert cc.check(15) == E2EStatus.INVALID    # invalid first frame: still waiting
    assert cc.check(13) == E2EStatus.INITIAL
    assert cc.check(14) == E2EStatus.OK
    assert cc.check(0) == E2EStatus.OK          # wrap 14 -> 0
    assert cc.check(0) == E2EStatus.REPEATED
    assert cc.check(3) == E2EStatus.OK_SOME_LOST and cc.last_lost == 2
    assert cc.check(4) == E2EStatus.OK and cc.last_lost == 0
    assert cc.check(15) == E2EStatus.INVALID    # state unchanged
    assert cc.check(5) == E2EStatus.OK
    cc.reset()
    assert cc.check(9) == E2EStatus.INITIAL


def test_counter_check_lost_across_wrap_and_wrong_sequence():
    cc = e2e.CounterCheck(max_delta=3)
    cc.check(13)
    assert cc.check(1) == E2EStatus.OK_SOME_LOST and cc.last_lost == 2  # 14, 0 lost
    assert cc.check(5) == E2EStatus.WRONG_SEQUENCE and cc.last_lost == 0  # delta 4
    assert cc.check(6) == E2EStatus.OK                                   # resynchronised
    assert cc.check(5) == E2EStatus.WRONG_SEQUENCE                       # delta 14 (old frame)
    assert E2EStatus.OK_SOME_LOST.accepted and not E2EStatus.REPEATED.accepted
    with pytest.raises(ValueError):
        cc.check(16)
    with pytest.raises(ValueError):
        e2e.CounterCheck(max_delta=0)


# --- loading errors ------------------------------------------------------------

def test_missing_dbc(tmp_path):
    path = tmp_path / "absent.dbc"
    with pytest.raises(dbc.DbcError, match="absent.dbc") as info:
        dbc.load(path)
    assert "\n" not in str(info.value)


def test_garbage_dbc(tmp_path):
    path = tmp_path / "garbage.dbc"
    path.write_text("this is not\na dbc file {{{\n")
    with pytest.raises(dbc.DbcError, match="garbage.dbc") as info:
        dbc.load(path)
    assert "\n" not in str(info.value)


def test_strict_violation_is_dbc_error(tmp_path):
    text = dbc.DBC_PATH.read_text().replace(
        "SG_ FuelInjection : 12|1@1+", "SG_ FuelInjection : 11|1@1+")  # overlaps AliveCounter
    path = tmp_path / "overlap.dbc"
    path.write_text(text)
    with pytest.raises(dbc.DbcError, match="overlap.dbc"):
        dbc.load(path)
    assert dbc.load(path, strict=False).get_message_by_name("EngineData")


def test_require_messages(db, tmp_path):
    dbc.require_messages(db)
    dbc.require_messages(db, [dbc.ENGINE_DATA, dbc.ECU_STATUS])
    with pytest.raises(dbc.DbcError) as info:
        dbc.require_messages(db, ["EngineData", "Foo", "Bar"])
    assert "Foo" in str(info.value) and "Bar" in str(info.value)
    assert "EngineData" not in str(info.value)
    with pytest.raises(dbc.DbcError, match="EngineData.Missing"):
        dbc.require_messages(db, {"EngineData": ["EngineSpeed", "Missing"]})
    text = dbc.DBC_PATH.read_text().replace(" SG_ IsgTorque ", " SG_ IsgTorqueX ")
    path = tmp_path / "renamed.dbc"
    path.write_text(text)
    with pytest.raises(dbc.DbcError, match="IsgData.IsgTorque"):
        dbc.require_messages(dbc.load(path))


def test_crc_checker_equals_check_crc():
    """e2e.crc_checker (the fast path of ecu.frames) gives check_crc's verdict on every payload:
    protected, one bit flipped, any length."""
    import random
    rng = random.Random(7)
    for data_id in (0x000, 0x100, 0x101, 0x7FF, 0xFFFF):
        check = e2e.crc_checker(data_id)
        for _ in range(3000):
            n = rng.choice((0, 1, 2, 7, 8, 8, 8, 9, 20))
            data = bytes(rng.getrandbits(8) for _ in range(n))
            if n == 8 and rng.random() < 0.5:
                data = e2e.protect(data_id, data)
                if rng.random() < 0.5:
                    bit = rng.randrange(64)
                    data = bytes(b ^ (1 << bit % 8) if k == bit // 8 else b for k, b in enumerate(data))
            assert check(data) == e2e.check_crc(data_id, data)
            assert check(bytearray(data)) == e2e.check_crc(data_id, data)


def test_crc_ok_rows_equals_check_crc():
    """e2e.crc_ok_rows (a replay's frames in bulk) gives check_crc's verdict on every 8-byte row:
    protected, one bit flipped, random."""
    import numpy as np
    rng = np.random.default_rng(7)
    for data_id in (0x000, 0x100, 0x101, 0x7FF, 0xFFFF):
        rows = rng.integers(0, 256, (3000, 8), dtype=np.uint8)
        for k in range(0, 3000, 2):
            rows[k] = np.frombuffer(e2e.protect(data_id, rows[k].tobytes()), np.uint8)
            if k % 4 == 0:
                bit = int(rng.integers(64))
                rows[k, bit // 8] ^= 1 << bit % 8
        got = e2e.crc_ok_rows(data_id, rows)
        assert got.tolist() == [e2e.check_crc(data_id, r.tobytes()) for r in rows]
        assert 600 < got.sum() < 1000          # the protected, unflipped half of the rows
