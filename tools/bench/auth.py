"""The cost of SecOC (dbc.secoc, --fd --auth) per frame: signing (plant), verifying (ECU), and the
ECU's whole input path (InputDecoder.accept + pop_samples) with and without it, on the plant's
own frames.  Each figure is the median over `repeat` runs of `frames` frames, CPU time of this
thread per frame."""
from __future__ import annotations

import itertools
import statistics
import time


def _per_frame_us(fn, items, repeat: int) -> float:
    runs = []
    for _ in range(repeat):
        batch = items()
        t0 = time.thread_time()
        for item in batch:
            fn(item)
        runs.append((time.thread_time() - t0) / len(batch) * 1e6)
    return round(statistics.median(runs), 2)


def secoc_cost(frames: int, repeat: int) -> dict:
    try:
        import cryptography  # noqa: F401
    except ImportError:
        return {"skipped": "the 'auth' extra (cryptography) is not installed"}
    import dbc
    from dbc import secoc
    from ecu.frames import InputDecoder
    from plant.can_front import FrameEncoder
    from plant.params import PlantParams
    from plant.simulate import simulate

    key = bytes(range(16))
    fid = 0x100
    pdu = bytes(8)
    signer = secoc.Signer(key)
    sign_us = _per_frame_us(lambda p: signer.secure(fid, p), lambda: [pdu] * frames, repeat)

    def signed():
        verifier.last.clear()
        return [signer.secure(fid, pdu) for _ in range(frames)]

    verifier = secoc.Verifier(key)
    verify_us = _per_frame_us(lambda f: verifier.verify(fid, f), signed, repeat)

    # the ECU's input path on the plant's EngineData and IsgData frames
    samples = list(itertools.islice(simulate(PlantParams(), starts=1, idle_s=0.5), max(1, frames // 2)))

    def path_us(with_auth: bool) -> float:
        def stream():
            enc = FrameEncoder(dbc.load(), signer=secoc.Signer(key) if with_auth else None)
            stream.decoder = InputDecoder(verifier=secoc.Verifier(key) if with_auth else None)
            return [m for s in samples for m in enc.encode(s) if m.arbitration_id != 0x1F0]

        def feed(msg):
            d = stream.decoder
            d.accept(msg, msg.timestamp)
            if msg.arbitration_id == 0x101:
                d.pop_samples()
        cost = _per_frame_us(feed, stream, repeat)
        path_frames.append(len(stream()))
        assert not stream.decoder.rejected, stream.decoder.rejected     # the figures are of accepted frames
        return cost

    path_frames: list[int] = []
    plain, authed = path_us(False), path_us(True)
    return {"sign_us_per_frame": sign_us, "verify_us_per_frame": verify_us,
            "ecu_input_us_per_frame_plain": plain, "ecu_input_us_per_frame_secoc": authed,
            "frames": frames, "input_path_frames": path_frames[0], "repeat": repeat,
            "profile": secoc.PROFILE}
