"""Synthetic CAN traffic for tools.bench: the plant's real frames plus filler, as candump text.

``plant_frames(seconds)`` runs the pure plant simulation (plant.simulate + its CAN encoder) and
returns its frames as arrays; ``traffic(n)`` tiles them to ``n`` frames and mixes in the ECU's
periodic outputs (EcuTorqueEstimate every 20 ms, EcuStatus every 100 ms, arbitrary payloads)
and filler frames on IDs the DBC does not know (as on a real vehicle bus);
``write_candump(path, traffic)`` writes them as ``candump -L`` lines (epoch timestamps).
"""
from __future__ import annotations

import numpy as np

FILLER_IDS = (0x0C0, 0x0C8, 0x130, 0x1A0, 0x2B0, 0x3E8, 0x410, 0x5F0)  # not in powertrain.dbc
EPOCH = 1_700_000_000


def plant_frames(seconds: float = 20.0, cycle_s: float = 0.01):
    """(t s, ids, payloads (n, 8) uint8) of the plant's frames over ``seconds`` of simulation."""
    import dbc
    from plant.can_front import FrameEncoder
    from plant.params import PlantParams
    from plant.simulate import simulate

    enc = FrameEncoder(dbc.load())
    ts, ids, data = [], [], []
    for sample in simulate(PlantParams(), starts=1000, idle_s=1.0, cycle_s=cycle_s):
        if sample.t > seconds:
            break
        for m in enc.encode(sample):
            ts.append(sample.t); ids.append(m.arbitration_id); data.append(bytes(m.data))
    return (np.array(ts), np.array(ids, np.uint32),
            np.frombuffer(b"".join(data), np.uint8).reshape(-1, 8))


def traffic(n_frames: int, filler_per_cycle: float = 1.4, seed: int = 1, base=None):
    """``n_frames`` frames in time order: (t, ids, payloads).  Per 10 ms: the plant's 3 frames,
    0.5 EcuTorqueEstimate and 0.1 EcuStatus (values following the plant's truth, as a
    working ECU's would) and ``filler_per_cycle`` filler frames (random payloads)."""
    rng = np.random.default_rng(seed)
    t0, id0, d0 = base if base is not None else plant_frames()
    period = float(t0[-1] - t0[0]) + 0.01
    cycles = int(np.ceil(n_frames / (3.6 + filler_per_cycle))) + 2
    reps = int(np.ceil(cycles * 3 / t0.size))
    k = np.arange(reps)[:, None]
    t_plant = (t0[None, :] + k * period).ravel()
    id_plant, d_plant = np.tile(id0, reps), np.tile(d0, (reps, 1))
    span = cycles * 0.01
    truth = np.flatnonzero(id_plant == 0x1F0)
    t_est, t_status = np.arange(0.0, span, 0.02) + 0.003, np.arange(0.0, span, 0.1) + 0.004
    src = truth[np.minimum(np.searchsorted(t_plant[truth], t_est), truth.size - 1)]
    est = np.zeros((t_est.size, 8), np.uint8)
    est[:, :4] = d_plant[src, :4]                         # damper torque, disturbance ~ truth
    est[:, 4] = (np.arange(t_est.size) % 15) | 0x10       # alive counter, estimate valid
    n_s = np.arange(t_status.size, dtype=np.uint64)
    word = (n_s % np.uint64(4)) | (n_s // np.uint64(500) << np.uint64(20)) \
        | (n_s % np.uint64(15) << np.uint64(52)) | (n_s // np.uint64(300) % np.uint64(256) << np.uint64(56))
    status = word.astype("<u8").view(np.uint8).reshape(-1, 8)
    n_fill = int(cycles * filler_per_cycle)
    t_fill = np.sort(rng.uniform(0.0, span, n_fill))
    t = np.concatenate([t_plant, t_est, t_status, t_fill])
    ids = np.concatenate([id_plant, np.full(t_est.size, 0x200, np.uint32),
                          np.full(t_status.size, 0x220, np.uint32),
                          rng.choice(np.array(FILLER_IDS, np.uint32), n_fill)])
    data = np.concatenate([d_plant, est, status, rng.integers(0, 256, (n_fill, 8), dtype=np.uint8)])
    order = np.argsort(t, kind="stable")[:n_frames]
    return t[order], ids[order], data[order]


_HEX = np.frombuffer(b"0123456789ABCDEF", np.uint8)


def candump_lines(t, ids, data, iface: bytes = b"can0") -> bytes:
    """``(EPOCH+t) iface III#DDDDDDDDDDDDDDDD\\n`` lines (3-digit IDs, 8-byte payloads)."""
    us = np.round((np.asarray(t) + EPOCH) * 1e6).astype(np.int64)
    n = us.size
    sec, frac = us // 1_000_000, us % 1_000_000
    head = np.frombuffer(b") " + iface + b" ", np.uint8)
    width = 1 + 10 + 1 + 6 + head.size + 3 + 1 + 16 + 1
    out = np.empty((n, width), np.uint8)
    col = 0

    def digits(v, k, col):
        for j in range(k):
            out[:, col + k - 1 - j] = 48 + (v // 10 ** j) % 10
        return col + k

    out[:, 0] = ord("("); col = digits(sec, 10, 1)
    out[:, col] = ord("."); col = digits(frac, 6, col + 1)
    out[:, col:col + head.size] = head
    col += head.size
    for j in range(3):
        out[:, col + 2 - j] = _HEX[(ids >> (4 * j)) & 0xF]
    col += 3
    out[:, col] = ord("#"); col += 1
    out[:, col:col + 16:2] = _HEX[data >> 4]
    out[:, col + 1:col + 16:2] = _HEX[data & 0xF]
    out[:, -1] = 10
    return out.tobytes()


def write_candump(path, frames, block: int = 500_000) -> int:
    """Write ``frames`` (t, ids, payloads) to ``path``; returns the byte count."""
    t, ids, data = frames
    size = 0
    with open(path, "wb") as f:
        for i in range(0, t.size, block):
            buf = candump_lines(t[i:i + block], ids[i:i + block], data[i:i + block])
            f.write(buf); size += len(buf)
    return size
