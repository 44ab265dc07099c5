"""ecu.frames.InputDecoder in-process: validation, E2E counters, pairing, dt, jitter, restarts.

Frames are plain can.Message objects.  Genuine frames of cycle k carry values that name k
(EngineSpeed = 10 + k rpm, IsgSpeed = 2000 + k rpm), so a test can check that every sample
pairs the two messages of one cycle and that no bad frame ever reaches a sample.
"""
from __future__ import annotations

import math
import random
from collections import Counter

import can
import cantools
import pytest
from hypothesis import given, settings, strategies as st

import dbc
from dbc import e2e
from ecu.frames import MIN_PAIRS, InputDecoder
from ecu.payload import range_checks, rows_reader, signal_reader

CYCLE = 0.01
ENG, ISG = 0x100, 0x101
RPM = 60 / (2 * math.pi)


def payload(db, name: str, k: int, counter: int | None = None, **override) -> bytes:
    msg = db.get_message_by_name(name)
    values = ({"EngineSpeed": 10.0 + k, "FuelInjection": 0} if name == dbc.ENGINE_DATA
              else {"IsgSpeed": 2000.0 + k, "IsgTorque": float(k % 100)})
    values.update(override)
    values.update(Crc=0, AliveCounter=k % e2e.COUNTER_MODULO if counter is None else counter)
    return e2e.protect(msg.frame_id, msg.encode(values, strict=False))


def frame(fid: int, data: bytes, t: float, **kw) -> can.Message:
    return can.Message(arbitration_id=fid, is_extended_id=kw.pop("is_extended_id", False), data=data,
                       timestamp=t, **kw)


def cycle_frames(db, k: int, t: float | None = None, t_isg: float | None = None, counter_base: int = 0):
    t = k * CYCLE if t is None else t
    c = (k + counter_base) % e2e.COUNTER_MODULO
    return [frame(ENG, payload(db, dbc.ENGINE_DATA, k, c), t),
            frame(ISG, payload(db, dbc.ISG_DATA, k, c), t if t_isg is None else t_isg)]


def run(decoder: InputDecoder, msgs) -> list:
    samples = []
    for m in msgs:
        decoder.accept(m, m.timestamp)
        samples.extend(decoder.pop_samples())
    return samples


def cycle_of(sample) -> int:
    """The cycle a sample's frames were sent in (a partial sample: from the frame that came)."""
    k_e = round(sample.engine_speed * RPM - 10) if math.isfinite(sample.engine_speed) else None
    k_i = round(sample.isg_speed * RPM - 2000) if math.isfinite(sample.isg_speed) else None
    assert k_e is not None or k_i is not None
    assert None in (k_e, k_i) or k_e == k_i, f"sample pairs EngineData of cycle {k_e} with IsgData of cycle {k_i}"
    return k_i if k_e is None else k_e


@pytest.fixture
def db():
    return dbc.load()


# ---- every rejection reason -----------------------------------------------------------------

def _narrow_dbc(float_speed: bool = False):
    """The contract with EngineSpeed limited to [0, 8000] rpm (or as an IEEE float)."""
    text = dbc.DBC_PATH.read_text()
    if float_speed:
        text = text.replace('SG_ EngineSpeed : 16|17@1- (0.125,0) [-8192|8191.875]',
                            'SG_ EngineSpeed : 16|32@1- (1,0) [-8192|8191.875]')
        text += '\nSIG_VALTYPE_ 256 EngineSpeed : 1;\n'
    else:
        text = text.replace('SG_ EngineSpeed : 16|17@1- (0.125,0) [-8192|8191.875]',
                            'SG_ EngineSpeed : 16|17@1- (0.125,0) [0|8000]')
    db = cantools.database.load_string(text, database_format="dbc")
    speed = db.get_message_by_name(dbc.ENGINE_DATA).get_signal_by_name("EngineSpeed")
    assert speed.is_float == float_speed and speed.minimum == (-8192 if float_speed else 0)
    return db


def test_every_rejection_reason_is_counted_and_none_reaches_a_sample():
    db = _narrow_dbc()
    dec = InputDecoder(db)
    msgs = [m for k in range(8) for m in cycle_frames(db, k)]
    t = 8 * CYCLE
    good = payload(db, dbc.ENGINE_DATA, 8)                    # what the sender sends next
    bad = [
        ("error_frame", can.Message(is_error_frame=True, arbitration_id=0x20000004, is_extended_id=True, timestamp=t)),
        ("remote_frame", can.Message(arbitration_id=ENG, is_remote_frame=True, dlc=8, timestamp=t)),
        ("fd_frame", can.Message(arbitration_id=ENG, is_fd=True, data=good, timestamp=t)),
        ("unknown_id", frame(0x123, bytes(8), t)),
        ("unknown_id", frame(ENG, good, t, is_extended_id=True)),     # a valid frame, but 29-bit
        ("dlc", frame(ENG, good[:7], t)),
        ("dlc", can.Message(arbitration_id=ENG, is_extended_id=False, data=good, dlc=7, timestamp=t, check=False)),
        ("crc", frame(ENG, bytes([good[0] ^ 0x01]) + good[1:], t)),
        ("timestamp", frame(ENG, good, math.nan)),
        ("counter_invalid", frame(ENG, payload(db, dbc.ENGINE_DATA, 8, counter=15), t)),
        ("counter_repeated", frame(ENG, payload(db, dbc.ENGINE_DATA, 7), t)),
        ("counter_sequence", frame(ENG, payload(db, dbc.ENGINE_DATA, 8, counter=(7 - 5) % 15), t)),
        ("range", frame(ENG, payload(db, dbc.ENGINE_DATA, 8, EngineSpeed=-500.0), t)),   # next counter, valid CRC
    ]
    samples = run(dec, msgs)
    for _, m in bad:
        assert dec.accept(m, t) is False
    # decode failures: cantools raising on an otherwise valid frame (the message's fast reader
    # left out, as for a message it cannot read: ecu.payload.signal_reader)
    original, reader = db.decode_message, dec.streams[ENG].read
    db.decode_message = lambda *a, **k: (_ for _ in ()).throw(ValueError("boom"))
    dec.streams[ENG].read = None
    assert dec.accept(frame(ENG, good, t), t) is False
    db.decode_message, dec.streams[ENG].read = original, reader
    ignored = frame(0x1F0, bytes(8), t)                       # PlantTruth: a contract ID, not an input
    assert dec.accept(ignored, t) is False
    samples += run(dec, cycle_frames(db, 8) + cycle_frames(db, 9))
    want = Counter(reason for reason, _ in bad)
    want["decode"] = 1
    assert dec.rejected == want
    assert dec.counts["ignored"] == 1
    assert dec.rejected_total == sum(want.values())
    # the genuine frame after the range- and decode-rejected ones (same counter) is accepted:
    # a rejected frame gives its counter back, so nothing genuine is lost
    assert [cycle_of(s) for s in samples] == list(range(10))
    assert all(s.dt == pytest.approx(CYCLE) for s in samples[1:])
    assert dec.lost_frames == 0


def test_range_checks_leave_out_only_signals_that_cannot_fail():
    """payload.range_checks names every signal a payload can put out of its DBC range: random
    payloads decode the others within range; a narrowed or IEEE float signal is checked."""
    rng = random.Random(11)
    for db, speed_checked in ((dbc.load(), False), (_narrow_dbc(), True), (_narrow_dbc(float_speed=True), True)):
        engine = db.get_message_by_name(dbc.ENGINE_DATA)
        assert ("EngineSpeed" in {name for name, _, _ in range_checks(engine)}) == speed_checked
        for msg in db.messages:
            checked = {name for name, _, _ in range_checks(msg)}
            for _ in range(300):
                values = db.decode_message(msg.frame_id, bytes(rng.getrandbits(8) for _ in range(msg.length)),
                                           decode_choices=False)
                for s in msg.signals:
                    if s.name not in checked:
                        assert s.minimum <= values[s.name] <= s.maximum, (msg.name, s.name)


def test_nan_values_are_range_rejections():
    db = _narrow_dbc(float_speed=True)
    dec = InputDecoder(db)
    run(dec, [m for k in range(3) for m in cycle_frames(db, k)])
    nan = payload(db, dbc.ENGINE_DATA, 3, EngineSpeed=math.nan)
    inf = payload(db, dbc.ENGINE_DATA, 3, EngineSpeed=math.inf)
    assert not dec.accept(frame(ENG, nan, 0.03), 0.03)
    assert not dec.accept(frame(ENG, inf, 0.03), 0.03)
    assert dec.rejected == {"range": 2}
    samples = run(dec, cycle_frames(db, 3))
    assert dec.rejected == {"range": 2} and dec.counts["accepted"] == 8
    assert all(math.isfinite(s.engine_speed) for s in samples)


# ---- counters, lost frames, dt --------------------------------------------------------------

def test_some_lost_gives_dt_of_n_cycles(db):
    dec = InputDecoder(db)
    lost = {5, 9, 10, 20}                          # both frames lost: one and two cycles
    eng_only_lost, isg_only_lost = {14}, {24}      # one frame lost: a partial sample (NaN channel)
    msgs = []
    for k in range(30):
        if k in lost:
            continue
        e, i = cycle_frames(db, k)
        msgs += [i] if k in eng_only_lost else [e] if k in isg_only_lost else [e, i]
    samples = run(dec, msgs)
    ks = [cycle_of(s) for s in samples]
    assert ks == [k for k in range(30) if k not in lost]
    for prev, s in zip(ks, samples[1:]):
        assert s.dt == pytest.approx(CYCLE * (cycle_of(s) - prev))
    assert {round(s.dt / CYCLE) for s in samples[1:]} == {1, 2, 3}
    partial = {cycle_of(s): s for s in samples if not (math.isfinite(s.engine_speed) and math.isfinite(s.isg_speed))}
    assert set(partial) == eng_only_lost | isg_only_lost
    assert math.isnan(partial[14].engine_speed) and partial[14].fuel_injection is None
    assert math.isfinite(partial[14].isg_speed) and math.isfinite(partial[14].isg_torque)
    assert math.isnan(partial[24].isg_speed) and math.isnan(partial[24].isg_torque)
    assert math.isfinite(partial[24].engine_speed) and partial[24].fuel_injection is not None
    assert dec.lost_frames == 2 * 1 + 2 * 2 + 2 * 1 + 1 + 1     # per stream, from the counter gaps
    assert dec.counts["unpaired"] == 2 and dec.rejected_total == 0


def test_three_lost_frames_resynchronise_on_the_next_two(db):
    """Counter delta 4 > max_delta: that frame is rejected, the next one confirms the new
    sequence, and the sequence step comes from the counter (dt = 5 cycles), not a guess."""
    dec = InputDecoder(db)
    msgs = [m for k in range(20) if k not in (6, 7, 8) for m in cycle_frames(db, k)]
    samples = run(dec, msgs)
    ks = [cycle_of(s) for s in samples]
    assert ks == [k for k in range(20) if k not in (6, 7, 8, 9)]
    assert samples[ks.index(10)].dt == pytest.approx(5 * CYCLE)
    assert dec.rejected == {"counter_sequence": 2}
    assert dec.counts["resync"] == 2 and dec.lost_frames == 2 * 4


def test_reordering_within_the_hold_back_still_pairs(db):
    dec = InputDecoder(db)
    rng = random.Random(3)
    msgs = []
    for k in range(40):
        pair = cycle_frames(db, k)
        if rng.random() < 0.5:
            pair.reverse()                         # IsgData before EngineData
        msgs += pair
    for j in range(1, len(msgs) - 1, 7):          # ISG k swapped with ENG k+1 now and then
        if msgs[j].arbitration_id == ISG and msgs[j + 1].arbitration_id == ENG:
            msgs[j], msgs[j + 1] = msgs[j + 1], msgs[j]
    samples = run(dec, msgs)
    assert [cycle_of(s) for s in samples] == list(range(40))
    assert all(s.dt == pytest.approx(CYCLE) for s in samples[1:])
    assert dec.rejected_total == 0 and dec.counts["unpaired"] == 0


def test_counter_restart_resynchronises(db):
    """The ISG sender restarts its counter at 0 without a pause: one frame is rejected, the
    second continues the new sequence and the pairing carries on with the right partners."""
    dec = InputDecoder(db)
    msgs = [m for k in range(20) for m in cycle_frames(db, k)]
    for k in range(20, 45):
        e, _ = cycle_frames(db, k)
        i = frame(ISG, payload(db, dbc.ISG_DATA, k, counter=(k - 20) % 15), k * CYCLE)
        msgs += [e, i]
    samples = run(dec, msgs)
    ks = [cycle_of(s) for s in samples]
    assert ks == list(range(45))                            # only cycle 20's IsgData is lost:
    assert math.isnan(samples[20].isg_speed)                # its EngineData leaves alone
    assert dec.rejected == {"counter_sequence": 1}
    assert dec.counts["counter_restart"] == 1
    after = [s for s in samples if cycle_of(s) >= 20]
    assert after[0].resync and not any(s.resync for s in after[1:])


def test_a_long_silence_restarts_the_streams(db):
    """Plant gone for 2 s, back with fresh counters: the first sample after is a resync with
    dt = one cycle (nothing interpolated across the silence); no frame is rejected."""
    dec = InputDecoder(db)
    msgs = [m for k in range(20) for m in cycle_frames(db, k)]
    msgs += [m for k in range(220, 260) for m in cycle_frames(db, k, counter_base=-220 + 7)]
    samples = run(dec, msgs)
    ks = [cycle_of(s) for s in samples]
    assert ks == list(range(20)) + list(range(220, 260))
    back = samples[20]
    assert back.resync and back.dt == pytest.approx(CYCLE)
    assert all(s.dt == pytest.approx(CYCLE) for s in samples[21:])
    assert dec.rejected_total == 0 and dec.lost_frames == 0


def test_forged_frames_between_genuine_ones_change_nothing(db):
    """Stale counters, copies, out-of-sequence and bad-CRC frames injected after every genuine
    frame: the samples are exactly those without them."""
    clean = run(InputDecoder(db), [m for k in range(60) for m in cycle_frames(db, k)])
    dec = InputDecoder(db)
    msgs = []
    for k in range(60):
        for m in cycle_frames(db, k):
            msgs.append(m)
            name = dbc.ENGINE_DATA if m.arbitration_id == ENG else dbc.ISG_DATA
            c = k % 15
            for counter in ((c - 5) % 15, (c - 4) % 15, c, 15):      # consecutive stale ones too
                msgs.append(frame(m.arbitration_id, payload(db, name, k + 50, counter=counter), m.timestamp + 1e-4))
            msgs.append(frame(m.arbitration_id, bytes([m.data[0] ^ 0xFF]) + bytes(m.data[1:]), m.timestamp + 2e-4))
    samples = run(dec, msgs)
    assert samples == clean
    assert dec.rejected == {"counter_sequence": 240, "counter_repeated": 120, "counter_invalid": 120, "crc": 120}
    # a second sender's pattern (ecu.input_guard: stale counters, repeats with other data) is
    # flagged; six frames per cycle in a burst are not yet a flood (3x the cycle + FLOOD_BURST)
    assert dec.conflicts == [dbc.ENGINE_DATA, dbc.ISG_DATA] and dec.floods == []


def test_jitter_does_not_change_dt_or_pairing(db):
    """Arrival jitter up to ±4.9 ms on every frame (half a cycle is 5 ms): with one pair to go
    by, the stream offset would often be found one cycle off."""
    for seed in range(20):
        rng = random.Random(seed)
        dec = InputDecoder(db)
        msgs = [m for k in range(60)
                for m in cycle_frames(db, k, t=k * CYCLE + rng.uniform(-0.0049, 0.0049),
                                      t_isg=k * CYCLE + rng.uniform(-0.0049, 0.0049))]
        msgs.sort(key=lambda m: m.timestamp)
        samples = run(dec, msgs)
        assert [cycle_of(s) for s in samples] == list(range(60)), f"seed {seed}"
        assert all(s.dt == pytest.approx(CYCLE) for s in samples[1:])


def test_samples_wait_for_enough_pairs_to_agree(db):
    dec = InputDecoder(db)
    out = run(dec, [m for k in range(MIN_PAIRS - 1) for m in cycle_frames(db, k)])
    assert out == []
    out = run(dec, cycle_frames(db, MIN_PAIRS - 1))
    assert [cycle_of(s) for s in out] == list(range(MIN_PAIRS))


# ---- property: random faults never mispair, never mis-time, never leak a bad frame ------------

fault = st.sampled_from(["ok"] * 12 + ["drop", "drop_eng", "dup", "swap", "stale", "crc", "range", "garbage"])


@settings(max_examples=int(__import__("os").environ.get("FUZZ_EXAMPLES", 150)), deadline=None, database=None)
@given(st.lists(fault, min_size=20, max_size=150), st.integers(0, 2 ** 32 - 1))
def test_random_fault_sequences_keep_samples_right(faults, seed):
    db = _narrow_dbc()
    rng = random.Random(seed)
    dec = InputDecoder(db)
    msgs = []
    for k, f in enumerate(faults):
        # stale frames are detectable only while the receiver's counter is near the sender's:
        # none after a run of losses, and not in two cycles in a row (two consecutive counters
        # a cycle apart are, to any E2E receiver, a sender that restarted)
        if f == "stale" and ("stale" in faults[max(0, k - 1):k] or "drop" in faults[max(0, k - 8):k]
                             or "drop_eng" in faults[max(0, k - 8):k]):
            f = "ok"
        j = (rng.uniform(-0.004, 0.004), rng.uniform(-0.004, 0.004))
        e, i = cycle_frames(db, k, t=k * CYCLE + j[0], t_isg=k * CYCLE + j[1])
        pair = {"drop": [], "drop_eng": [i], "swap": [i, e], "dup": [e, e, i, i]}.get(f, [e, i])
        if f in ("stale", "crc", "range", "garbage"):
            name = rng.choice([dbc.ENGINE_DATA, dbc.ISG_DATA])
            fid = ENG if name == dbc.ENGINE_DATA else ISG
            data = {"stale": lambda: payload(db, name, k + 99, counter=(k - 6) % 15),
                    "crc": lambda: bytes([e.data[0] ^ 0x10]) + bytes(e.data[1:]),
                    "range": lambda: payload(db, dbc.ENGINE_DATA, k + 1, EngineSpeed=-100.0),
                    "garbage": lambda: bytes(rng.randrange(256) for _ in range(8))}[f]()
            if f == "range":
                fid = ENG
            if f == "garbage" and e2e.check_crc(fid, data):
                data = bytes([data[0] ^ 0xFF]) + data[1:]
            pair = [e, frame(fid, data, e.timestamp + 1e-4), i]
        msgs += pair
    msgs.sort(key=lambda m: m.timestamp)
    samples = run(dec, msgs)
    ks = [cycle_of(s) for s in samples]                           # pairs of one cycle only
    assert ks == sorted(set(ks))                                  # in order, no repeats
    for prev, s in zip(ks, samples[1:]):
        if not s.resync:
            assert s.dt == pytest.approx(CYCLE * (cycle_of(s) - prev))
    assert all(0 <= k < len(faults) and faults[k] != "drop" for k in ks)
    # a cycle whose EngineData was dropped leaves (if at all) as a partial sample, never paired
    assert all(math.isnan(s.engine_speed) for k, s in zip(ks, samples) if faults[k] == "drop_eng")


def test_conflict_monitor_counts_the_window():
    """ConflictMonitor (its clean-frame shortcut included): n is the anomalies among the last
    CONFLICT_FRAMES notes, raised at CONFLICT_RAISE, cleared at CONFLICT_CLEAR or fewer."""
    import random
    from collections import deque as _deque

    from ecu.input_guard import CONFLICT_CLEAR, CONFLICT_FRAMES, CONFLICT_RAISE, ConflictMonitor
    rng = random.Random(11)
    mon, window, active, raised = ConflictMonitor(), _deque(maxlen=CONFLICT_FRAMES), False, 0
    for k in range(5000):
        anomaly = rng.random() < (0.4 if (k // 300) % 2 else 0.02)
        mon.note(anomaly)
        window.append(anomaly)
        n = sum(window)
        if not active and n >= CONFLICT_RAISE:
            active, raised = True, raised + 1
        elif active and n <= CONFLICT_CLEAR:
            active = False
        assert (mon.n, mon.active, mon.raised, list(mon.flags)) == (n, active, raised, list(window))
    assert raised > 3


# ---- a replay's frames checked and decoded in bulk (InputDecoder.screen) ------------------------

def test_rows_reader_equals_signal_reader():
    """rows_reader decodes a batch of payloads to signal_reader's values, of the same Python types
    (ints stay ints, raw·scale + offset rounded alike): signed, unsigned, int and float factors."""
    import numpy as np
    text = dbc.DBC_PATH.read_text() + """
BO_ 1536 Mixed: 8 PLANT
 SG_ Signed12 : 0|12@1- (3,-7) [-10000|10000] "" ECU
 SG_ Unsigned9 : 12|9@1+ (1,0.5) [0|600] "" ECU
 SG_ Scaled20 : 21|20@1- (0.001953125,-100.25) [-3000|3000] "" ECU
 SG_ Bit : 41|1@1+ (1,0) [0|1] "" ECU
 SG_ Odd : 42|22@1+ (0.1,3) [0|500000] "" ECU
"""
    db = cantools.database.load_string(text, database_format="dbc")
    rows = np.random.default_rng(3).integers(0, 256, (2000, 8), dtype=np.uint8)
    checked = 0
    for msg in db.messages:
        read, read_rows = signal_reader(msg), rows_reader(msg)
        if read is None:
            assert read_rows is None
            continue
        for row, got in zip(rows, read_rows(rows)[0]):
            want = read(row.tobytes())
            assert got == want and [type(v) for v in got.values()] == [type(v) for v in want.values()]
        checked += 1
    assert checked >= 3


def test_screened_frames_are_accepted_and_rejected_as_plain_ones(db):
    """Frames carrying InputDecoder.screen's bulk results (tools.replay's LogFrame) give the
    samples and the rejection counts of the same frames without them: valid, a bad CRC, an
    out-of-range value, a wrong DLC, an unknown ID."""
    import numpy as np
    from tools.replay import LogFrame
    from tools.logio.base import KIND_DATA
    narrow = _narrow_dbc()
    msgs = [m for k in range(60) for m in cycle_frames(narrow, k)]
    msgs[41] = frame(ENG, bytes([msgs[41].data[0] ^ 1]) + bytes(msgs[41].data[1:]), msgs[41].timestamp)
    msgs[52] = frame(ENG, payload(narrow, dbc.ENGINE_DATA, 26, EngineSpeed=-500.0), msgs[52].timestamp)
    msgs.insert(30, frame(0x123, bytes(8), msgs[30].timestamp))
    msgs.insert(70, frame(ISG, bytes(6), msgs[70].timestamp))
    plain, bulk = InputDecoder(narrow), InputDecoder(narrow)
    rows = np.zeros((len(msgs), 8), np.uint8)
    for i, m in enumerate(msgs):
        rows[i, :len(m.data)] = np.frombuffer(bytes(m.data), np.uint8)
    screened = bulk.screen(np.array([m.arbitration_id for m in msgs]), np.zeros(len(msgs), bool),
                           np.ones(len(msgs), bool), np.array([m.dlc for m in msgs]), rows)
    assert len(screened) == len(msgs) - 2 and sum(not ok for ok, _, _ in screened.values()) == 1
    assert sum(fine is False for _, _, fine in screened.values()) == 1      # the -500 rpm
    logged = [LogFrame(m.timestamp, m.arbitration_id, False, KIND_DATA, m.dlc, bytes(m.data), screened.get(i))
              for i, m in enumerate(msgs)]
    want, got = run(plain, msgs), run(bulk, logged)
    assert got == want and len(want) == 60     # (a rejected frame leaves its partner a partial sample)
    assert bulk.rejected == plain.rejected == Counter(crc=1, range=1, dlc=1, unknown_id=1)
