"""The store section: what one start's write costs the ECU (ecu.store.Store.record: one SQLite
transaction in WAL mode, synchronous=NORMAL as the ECU runs it; FULL, an fsync per write, for
comparison) once the history holds 100,000 starts, and what opening such a store costs (its
quick_check, once at start-up)."""
from __future__ import annotations

import json
import math
import time
from pathlib import Path

from ecu.store import Store

ROWS = 100_000
LEARNED = {"keq": 1585.0, "gear_ratio": 2.1, "inertia_isg": 0.0876, "inertia_ice": 0.38}


def _report(start_id: int) -> dict:
    """A StartReport.to_dict() of the usual size (~750 bytes of JSON, as the issue measured)."""
    return {"start_id": start_id, "t_start": 12.34, "t_end": 13.96, "resonance_frequency_hz": 14.52,
            "resonance_amplitude_nm": 212.7, "band_hz": [13.1, 16.0], "paper_frequency_hz": 14.6,
            "paper_band_hz": [13.0, 16.2], "natural_frequency_hz": 14.49, "damping_ratio": 0.081,
            **LEARNED, "std_errors": {k: 0.001 * v for k, v in LEARNED.items()}, "params_accepted": True,
            "reasons": ["resonance found in the band", "learning accepted: 117 samples, residual 1.2 %"],
            "samples": 162, "analysis_ms": 1.52, "model_source": "learned", "assumptions": []}


def _pct(values, q):
    values = sorted(values)
    return round(1e3 * values[min(len(values) - 1, int(q * len(values)))], 3)


def store_write_cost(tmp: Path, writes: int, rows: int = ROWS) -> dict:
    tmp.mkdir(parents=True, exist_ok=True)
    path = tmp / "bench-store.db"
    for p in tmp.glob("bench-store.db*"):
        p.unlink()
    report = json.dumps(_report(0))
    t0 = time.perf_counter()
    with Store(path) as s:          # the history, built at once (executemany, one transaction)
        s.append_rows((i, 1.7e9 + i, "accepted" if i % 4 else "rejected", 1 if i % 4 else 0, "[]",
                       *LEARNED.values(), report) for i in range(1, rows + 1))
    build_s = time.perf_counter() - t0
    out = {"rows": rows, "writes": writes, "build_s": round(build_s, 2)}
    k = rows
    for sync in ("NORMAL", "FULL"):
        t0 = time.perf_counter()
        s = Store(path, synchronous=sync)
        s.load()
        open_s = time.perf_counter() - t0
        wall, cpu = [], []
        try:
            for k in range(k + 1, k + 1 + writes):
                rep = _report(k)
                w0, c0 = time.perf_counter(), time.thread_time()
                s.record(rep, LEARNED if k % 4 else None)
                cpu.append(time.thread_time() - c0)
                wall.append(time.perf_counter() - w0)
        finally:
            s.close()
        stats = lambda v: {"p50": _pct(v, 0.5), "p99": _pct(v, 0.99), "max": _pct(v, 1.0)}
        key = "" if sync == "NORMAL" else "full_"
        out |= {f"{key}write_wall_ms": stats(wall), f"{key}write_cpu_ms": stats(cpu),
                f"{key}mean_wall_ms": round(1e3 * math.fsum(wall) / len(wall), 3)}
        if sync == "NORMAL":
            out["open_s"] = round(open_s, 3)
    out["db_mb"] = round(path.stat().st_size / 1e6, 1)
    return out
