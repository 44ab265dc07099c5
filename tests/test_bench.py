"""Smoke test of tools.bench: the --quick run finishes and writes the JSON keys.

No timing assertions (the figures depend on the machine); the bus and load sections run
only inside a private network namespace (make test) and are 'skipped' elsewhere.
"""
import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

SECTIONS = ("plant", "ecu", "bus", "load", "flood", "decode", "analysis", "store", "memory")


@pytest.mark.slow
def test_quick_bench_emits_json(tmp_path):
    out = tmp_path / "bench.json"
    proc = subprocess.run([sys.executable, "-m", "tools.bench", "--quick", "--json", str(out)],
                          cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "target" in proc.stdout and "Traceback" not in proc.stderr
    res = json.loads(out.read_text())
    assert {"meta", "targets", *SECTIONS} <= set(res)
    for name in SECTIONS:
        assert "error" not in res[name], (name, res[name].get("traceback"))
    assert {"ticks", "analysis", "cwt", "filler_capacity", "model_switch", "secoc"} <= set(res["ecu"])
    assert "verify_us_per_frame" in res["ecu"]["secoc"] or "skipped" in res["ecu"]["secoc"]
    assert {"20ms", "10ms", "1ms"} <= set(res["ecu"]["ticks"])
    assert {"tools_decode", "logreader_script", "cantools_cli", "identical_csv", "speedup_cpu",
            "fixed_costs", "breakdown"} <= set(res["decode"])
    assert res["decode"]["identical_csv"]["same"] is True
    assert "x_realtime" in res["plant"] and "s_per_start" in res["analysis"]
    assert res["store"]["rows"] == 100_000 and {"p50", "p99", "max"} <= set(res["store"]["write_wall_ms"])
    if res["meta"]["multicast"]:
        assert {"timing", "startup", "ecu_rss_mb"} <= set(res["bus"])
        assert {"ecu", "udp", "ecu_max_ok_rate"} <= set(res["load"])
        assert {"overruns_not_starved", "plant_starts", "reports", "learned", "shed"} <= set(res["flood"])
    else:
        assert "skipped" in res["bus"] and "skipped" in res["load"] and "skipped" in res["flood"]
    assert all({"target", "figure", "met"} <= set(t) for t in res["targets"])


def test_a_quick_run_does_not_judge_what_its_size_cannot():
    """--quick decodes 20,000 frames (fixed costs dominate: 1.03x where 2,000,000 give 12x) and
    runs one start: those targets are n/a (quick run), the figure kept; other modes judge them."""
    from tools.bench.targets import target_status, targets
    results = {"decode": {"speedup_cpu": 1.03, "frames": 20_000},
               "ecu": {"ticks": {"10ms": {"cpu_ms": {"p99": 1.5}}}, "analysis": {"p50": 30.0}}}
    by = lambda rows: {t["target"].split(" ")[0] + t["target"][-12:]: t for t in rows}
    quick = by(targets({**results, "meta": {"mode": "quick"}}, {}))
    full = by(targets({**results, "meta": {"mode": "default"}}, {}))
    decode = next(k for k in quick if k.startswith("tools.decode"))
    tick = next(k for k in quick if k.startswith("ECU") and "10ms" in k)
    analysis = next(k for k in quick if k.startswith("post-start"))
    for key in (decode, tick):
        assert quick[key]["met"] is None and target_status(quick[key]) == "n/a (quick run)"
        assert quick[key]["figure"] == full[key]["figure"] and target_status(full[key]) == "NOT MET"
    assert target_status(quick[analysis]) == "NOT MET"           # a small run judges this one
    assert all(target_status(t) == "not measured" for t in quick.values() if t["figure"] is None)
