"""The batch path of tools.analyze (no cyclic frames, frames on ignored IDs counted unread, the
streamed truth) gives the live ECU's reports exactly; the input frames' fast decoder is cantools."""
import contextlib
import os
import random

import pytest

import dbc
from ecu.payload import signal_reader
from ecu.pipeline import EcuPipeline
from ecu.service import EcuService
from plant.__main__ import main as plant_main
from tools.analyze import analyze_logs
from tools.logio.readers import iter_can_messages
from tools.rig.replay_bus import ReplayBus, drive


def test_signal_reader_decodes_as_cantools():
    db, rng = dbc.load(), random.Random(7)
    for msg in db.messages:
        read = signal_reader(msg)
        assert read is not None, msg.name           # our contract: little-endian integer signals
        for _ in range(2000):
            data = bytes(rng.getrandbits(8) for _ in range(msg.length))
            want = db.decode_message(msg.frame_id, data, decode_choices=False)
            got = read(data)
            assert got == want and [type(got[k]) for k in want] == [type(v) for v in want.values()]
        assert read(bytes(msg.length - 1)) is None     # a short payload: cantools' error path


def _live_reports(frames, tick_s=0.02):
    """EcuService on the in-process bus, frame objects of python-can, cyclic frames encoded and
    sent, ticking every tick_s of the log's clock with another phase than tools.analyze."""
    bus, reports = ReplayBus(record=False), []
    pipe = EcuPipeline(keep_reports=None)
    service = EcuService(bus, pipe, emit=lambda e: None)
    drive(service, bus, frames, tick_s=tick_s)
    assert bus.sent_count > 0                                # the cyclic frames went out
    return list(pipe.reports)


@pytest.mark.parametrize("cycle_ms, lose_every", [(10, 0), (1, 37)])
def test_batch_path_equals_the_live_service(tmp_path, cycle_ms, lose_every):
    log = tmp_path / "plant.log"
    with open(os.devnull, "w") as null, contextlib.redirect_stdout(null):
        assert plant_main(["--log", str(log), "--starts", "1" if cycle_ms == 1 else "2", "--idle", "0.3",
                           "--initial-rest", "0.2", "--cycle-ms", str(cycle_ms), "--speed-noise-rpm", "2",
                           "--isg-disturbance-nm", "3", "--seed", "1"]) == 0
    frames = list(iter_can_messages([log]))
    if lose_every:     # every n-th input frame lost: partial samples, predictions across the gaps
        frames = [m for k, m in enumerate(frames) if m.arbitration_id not in (0x100, 0x101) or k % lose_every]
        log = tmp_path / "lossy.log"
        with open(log, "w") as f:
            for m in frames:
                f.write(f"({m.timestamp:.6f}) can0 {m.arbitration_id:03X}#{bytes(m.data).hex().upper()}\n")
    live = _live_reports(frames)
    batch = analyze_logs([log], keep_windows=False)
    assert len(live) == len(batch.starts) >= 1
    for want, got in zip(live, batch.starts):
        assert got.report.window is None and got.truth is not None
        a, b = want.to_dict(), got.report.to_dict()
        a.pop("analysis_ms"), b.pop("analysis_ms")
        assert a == b                                       # every number, bit for bit
        assert want.model_after == got.report.model_after   # the learned parameters the ECU goes on with
    if lose_every:
        assert batch.frames["lost_frames"] > 0 and batch.frames["unpaired"] > 0


def test_eskf_keeps_its_prior_and_treats_inf_as_lost():
    """x_prior is the prediction (not the updated state); a non-finite speed is a lost one."""
    from ecu.eskf import Eskf
    from ecu.model import DrivetrainModel
    e = Eskf(DrivetrainModel())
    e.warm(0.01)
    e.reset(50.0, 100.0)
    e.step(0.01, 20.0, 52.0, 103.0)
    assert not (e.x_prior == e.x_post).all()
    e2 = Eskf(DrivetrainModel())
    e2.warm(0.01)
    for f, speed in ((e, float("inf")), (e2, float("nan"))):
        f.reset(50.0, 100.0)
        f.step(0.01, 20.0, speed, 101.0)
    assert (e.x == e2.x).all() and (e.P == e2.P).all()


def test_replay_frames_payloads_as_the_chunk_rows():
    """tools.replay._frames slices each payload from the chunk's bytes: the same bytes as
    data[i, :dlc] (dlc 0..8, over 8 kept to the row), the chunk's payload for remote, error, FD
    and long frames; rows without a finite time left out, ignored IDs as None."""
    from tools.logio.base import KIND_DATA, KIND_ERROR, KIND_FD, KIND_REMOTE, make_chunk
    from tools.replay import _frames
    rng = random.Random(5)
    n = 400
    kinds = [rng.choice((KIND_DATA,) * 6 + (KIND_ERROR, KIND_REMOTE, KIND_FD)) for _ in range(n)]
    dlcs = [rng.choice((0, 1, 5, 8, 8, 8, 12, 15)) for _ in range(n)]
    ts = [float("nan") if rng.random() < 0.05 else 0.001 * i for i in range(n)]
    ids = [rng.choice((0x100, 0x101, 0x200, 0x7FF)) for _ in range(n)]
    ext = [rng.random() < 0.1 for _ in range(n)]
    data = [rng.getrandbits(8) for _ in range(8 * n)]
    long = {i: bytes(rng.getrandbits(8) for _ in range(20)) for i in range(n) if kinds[i] == KIND_FD and i % 2}
    chunk = make_chunk((ts, ids, ext, dlcs, data, kinds), "test", long)
    got = list(_frames(chunk, frozenset({0x200})))
    rows = [i for i in range(n) if ts[i] == ts[i]]
    assert [t for t, _ in got] == [ts[i] for i in rows]
    for (_, frame), i in zip(got, rows):
        if kinds[i] == KIND_DATA and not ext[i] and ids[i] == 0x200:
            assert frame is None
            continue
        want = chunk.data[i, :dlcs[i]].tobytes() if kinds[i] == KIND_DATA and i not in long else chunk.payload(i)
        assert frame.data == want and frame.dlc == dlcs[i] and frame.arbitration_id == ids[i]
        assert (frame.is_error_frame, frame.is_remote_frame, frame.is_fd) == \
            (kinds[i] == KIND_ERROR, kinds[i] == KIND_REMOTE, kinds[i] == KIND_FD)
