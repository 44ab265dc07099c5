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

SECTIONS = ("plant", "ecu", "bus", "load", "decode", "analysis")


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
    assert {"ticks", "analysis", "cwt", "filler_capacity", "model_switch"} <= set(res["ecu"])
    assert {"20ms", "10ms", "1ms"} <= set(res["ecu"]["ticks"])
    assert {"tools_decode", "logreader_script", "cantools_cli", "identical_csv", "speedup_cpu",
            "fixed_costs", "breakdown"} <= set(res["decode"])
    assert res["decode"]["identical_csv"]["same"] is True
    assert "x_realtime" in res["plant"] and "s_per_start" in res["analysis"]
    if res["meta"]["multicast"]:
        assert {"timing", "startup", "ecu_rss_mb"} <= set(res["bus"])
        assert {"ecu", "udp", "ecu_max_ok_rate"} <= set(res["load"])
    else:
        assert "skipped" in res["bus"] and "skipped" in res["load"]
    assert all({"target", "figure", "met"} <= set(t) for t in res["targets"])
