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

SECTIONS = ("plant", "ecu", "bus", "live", "load", "flood", "decode", "analysis", "store", "memory")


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
    assert {"ticks", "analysis", "cwt", "filler_capacity", "wake_penalty", "model_switch", "secoc"} <= set(res["ecu"])
    wake = res["ecu"]["wake_penalty"]
    assert wake["after_sleep_ms"]["n"] == wake["back_to_back_ms"]["n"] == wake["ticks"] > 0
    assert "verify_us_per_frame" in res["ecu"]["secoc"] or "skipped" in res["ecu"]["secoc"]
    assert {"20ms", "10ms", "1ms"} <= set(res["ecu"]["ticks"])
    assert all({"cpu_ms", "process_cpu_ms", "wall_ms"} <= set(t) for t in res["ecu"]["ticks"].values())
    assert {"default_blas_threads_ms", "default_blas_threads_thread_ms"} <= set(res["ecu"]["model_switch"])
    meta = res["meta"]          # what the figures were measured on
    assert len(meta["load_avg_start"]) == 3 and len(meta["load_avg_end"]) == 3
    assert meta["steal_pct"] is None or 0.0 <= meta["steal_pct"] <= 100.0
    machine = meta["machine"]
    assert machine["logical_cores"] >= 1 and machine["python"] == ".".join(map(str, sys.version_info[:3]))
    assert machine["numpy"] and machine["python_can"] and machine["command"].endswith("--json " + str(out))
    assert machine["git"] is None or len(machine["git"]["commit"]) == 40
    assert {"cpu_model", "kernel", "scipy"} <= set(machine)
    assert {"tools_decode", "logreader_script", "cantools_cli", "identical_csv", "speedup_cpu",
            "fixed_costs", "breakdown"} <= set(res["decode"])
    assert res["decode"]["identical_csv"]["same"] is True
    assert "x_realtime" in res["plant"] and "s_per_start" in res["analysis"]
    assert res["store"]["rows"] == 100_000 and {"p50", "p99", "max"} <= set(res["store"]["write_wall_ms"])
    if res["meta"]["multicast"]:
        assert {"timing", "startup", "ecu_rss_mb", "default_scheduler", "ecu_timing"} <= set(res["bus"])
        assert {"10ms", "1ms"} <= set(res["live"])
        for x in res["live"].values():
            assert x["repeat"] == 1 and len(x["runs"]) == 1
            assert {"tick_ms_p99", "overruns", "analysis_ms_max", "EcuTorqueEstimate_jitter_ms_p99"} <= set(x["spread"])
        assert {"ecu", "udp", "ecu_max_ok_rate"} <= set(res["load"])
        assert {"overruns_not_starved", "plant_starts", "reports", "learned", "shed"} <= set(res["flood"])
    else:
        assert all("skipped" in res[k] for k in ("bus", "live", "load", "flood"))
    assert all({"target", "figure", "met"} <= set(t) for t in res["targets"])


def test_a_quick_run_does_not_judge_what_its_size_cannot():
    """--quick decodes 20,000 frames (fixed costs dominate: 1.03x where 2,000,000 give 12x) and
    runs one start: those targets are n/a (quick run), the figure kept; other modes judge them."""
    from tools.bench.targets import target_status, targets
    results = {"decode": {"speedup_cpu": 1.03, "frames": 20_000},
               "ecu": {"ticks": {"10ms": {"cpu_ms": {"p99": 1.5}}}, "analysis": {"p50": 30.0}}}
    by = lambda rows: {t["target"]: t for t in rows}
    quick = by(targets({**results, "meta": {"mode": "quick"}}, {}))
    full = by(targets({**results, "meta": {"mode": "default"}}, {}))
    decode = next(k for k in quick if k.startswith("tools.decode"))
    tick = next(k for k in quick if k.startswith("ECU tick CPU") and "10ms" in k)
    analysis = next(k for k in quick if k.startswith("post-start"))
    for key in (decode, tick):
        assert quick[key]["met"] is None and target_status(quick[key]) == "n/a (quick run)"
        assert quick[key]["figure"] == full[key]["figure"] and target_status(full[key]) == "NOT MET"
    assert target_status(quick[analysis]) == "NOT MET"           # a small run judges this one
    assert all(target_status(t) == "not measured" for t in quick.values() if t["figure"] is None)


def test_a_quick_run_marks_the_live_p99_targets_n_a():
    live = {"1ms": {"spread": {"tick_ms_p99": {"max": 3.1}, "overruns": {"max": 1}, "analysis_ms_max": {"max": 12.0}},
                    "runs": [{"reports": 1, "overruns": 1}]}}
    for mode, word in (("quick", "n/a (quick run)"), ("default", "NOT MET")):
        rows = [t for t in targets_of({"live": live, "meta": {"mode": mode}}) if t["target"].startswith("live")
                and "1ms" in t["target"]]
        assert len(rows) == 3 and {status(t) for t in rows} == {word}


def targets_of(results):
    from tools.bench.targets import targets
    return targets(results, {})


def status(t):
    from tools.bench.targets import target_status
    return target_status(t)


def test_the_readme_block_is_rewritten_between_its_markers_only():
    from tools.bench.readme import BEGIN, END, ReadmeError, block, rewrite
    meta = {"started": "2026-01-01 00:00:00", "load_avg_start": (1.0, 0.5, 0.25), "load_avg_end": (2.0, 1.0, 0.5),
            "machine": {"command": "python -m tools.bench --readme", "cpu_model": "Some CPU", "logical_cores": 2,
                        "python": "3.11.7", "numpy": "2.0", "python_can": "4.6.1",
                        "git": {"commit": "0123456789abcdef" * 2 + "01234567", "dirty": False}}}
    text = f"# title\nbefore\n{BEGIN}\nold table\n{END}\nafter\n"
    new = rewrite(text, block("section  metric  value\nrow", meta))
    assert new.startswith("# title\nbefore\n" + BEGIN) and new.endswith(END + "\nafter\n")
    inside = new[new.index(BEGIN) + len(BEGIN):new.index(END)]
    assert "old table" not in inside and "`python -m tools.bench --readme`" in inside
    assert "commit 0123456789ab" in inside and "Some CPU, 2 logical cores" in inside and "1.00 0.50 0.25" in inside
    assert rewrite(new, block("section  metric  value\nrow", meta)) == new          # idempotent
    with pytest.raises(ReadmeError):
        rewrite("# no markers\n", "x")
    readme = (ROOT / "README.md").read_text(encoding="utf-8")
    assert readme.count(BEGIN) == 1 and readme.count(END) == 1            # the README holds its block


def test_readme_without_markers_is_refused_before_the_run(tmp_path):
    path = tmp_path / "README.md"
    path.write_text("# no markers here\n")
    r = subprocess.run([sys.executable, "-m", "tools.bench", "--readme", str(path)], cwd=ROOT,
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "--readme" in r.stderr and "Traceback" not in r.stderr
    assert path.read_text() == "# no markers here\n"


def test_cpu_model_from_cpuinfo():
    from tools.bench.machine import cpu_model
    assert cpu_model("processor\t: 0\nmodel name\t: AMD  EPYC 7B13\nflags\t: x\n") == "AMD EPYC 7B13"
    assert cpu_model("processor\t: 0\nBogoMIPS\t: 50.00\n") is None


def test_steal_share_from_two_proc_stat_samples():
    from tools.bench.machine import cpu_times, steal_pct
    a = {"busy": 100, "idle": 800, "steal": 100}
    b = {"busy": 300, "idle": 1500, "steal": 200}
    assert steal_pct(a, b) == 10.0        # 100 of 1,000 ticks
    assert steal_pct(None, b) is None and steal_pct(a, a) is None
    now = cpu_times()
    assert now is None or set(now) == {"busy", "idle", "steal"}
