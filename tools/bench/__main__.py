"""python -m tools.bench — the emulator against its budgets and against the tools users would
pick instead, side by side in one run.

    python -m tools.bench [--quick | --long] [--frames N] [--seconds S] [--json PATH]
                          [--only SECTION,...] [--keep DIR] [--repeat N] [--readme]

Sections (all by default): plant, ecu (tick cost at 20/10/1 ms input, thread and process CPU,
min / median / max over --repeat runs, the same ticks after the live period's sleep, post-start
analysis, CWT vs PyWavelets, SecOC's sign and verify cost per frame), bus (output period and
jitter seen by an independent listener process, drift, start-up, ECU memory; the ECU under
SCHED_FIFO, the default scheduler beside it), live (plant + ECU as two processes at 10 and 1 ms
input, --repeat runs: tick wall, overruns, analysis, jitter beside the in-process figures), load (input frame rate the ECU handles; where udp_multicast
drops), flood (plant + ECU + a node flooding EngineData with valid CRCs at 10k frames/s: tick
overruns not starved, starts reported, none learned; tools/bench/flood.py), decode (tools.decode vs a per-frame can.LogReader + decode_message + csv script vs
``cantools decode``, on a generated candump log), analysis (a long log with many starts),
store (one start's write into a 100,000-start SQLite store, p50/p99/max, as the ECU writes
(WAL, synchronous=NORMAL) and with an fsync per write (FULL); its opening),
memory (an in-process ECU pipeline's peak RSS over 1,000 starts),
fleet (python -m tools.fleet: starts/s on 1 and 2 workers, cost per start at 10/100/1,000 logs,
worker RSS, Dask LocalCluster vs the pool, a re-run with nothing changed; tools/bench/fleet.py).

Every figure is a ratio, a rate or a percentile measured in this run: the machine is shared
and noisy, so compare within a run, not across runs.  The bus and load sections open
udp_multicast buses and run only inside a private network namespace
(``../shared/tools/in-private-netns``, IN_PRIVATE_NETNS=1) or with CAN_ALLOW_MULTICAST=1;
elsewhere they are reported as skipped.  ``--quick`` is a smoke run (seconds, small sizes);
``--long`` runs the bus 10 minutes (the drift check) and decodes 2,000,000 frames.
Exit status 0 (targets missed are reported, not failures), 2 on bad arguments.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import sys
import tempfile
import time
import traceback
from pathlib import Path

from tools.bench.targets import get, target_status, targets

SECTIONS = ("plant", "ecu", "bus", "live", "load", "flood", "decode", "analysis", "store", "memory", "fleet")
LOAD_RATES = (2000, 4000, 7400, 8750, 12000, 16000, 24000, 32000, 48000)
README = Path(__file__).resolve().parents[2] / "README.md"
ANCHOR = ("python-can users report 10 ms frames at 17 ms and 20 ms frames jittering to "
          "15-38 ms (python-can issues 1176, 1262)")


def _config(args) -> dict:
    quick, long = args.quick, args.long
    return {"tick_starts": 1 if quick else 3, "analysis_repeat": 5 if quick else 20,
            "cwt_repeat": 50 if quick else 300, "plant_starts": 1 if quick else 5,
            "bus_seconds": args.seconds or (3.0 if quick else 600.0 if long else 15.0),
            "load_rates": (2000, 8750) if quick else LOAD_RATES, "load_seconds": 1.0 if quick else 2.0,
            "udp_rates": () if quick else (64000, 96000),
            "frames": args.frames or (20_000 if quick else 2_000_000 if long else 1_000_000),
            "cantools_frames": 20_000 if quick else None, "analysis_starts": 2 if quick else 40,
            "secoc_frames": 2_000 if quick else 20_000, "secoc_repeat": 3 if quick else 7,
            "store_writes": 200 if quick else 2000,
            "memory_starts": 40 if quick else 1000,
            "flood_rate": 10000.0, "flood_starts": 1 if quick else 3,
            "fleet": dict(sizes=(2, 4, 8), throughput_logs=4, base=2, repeats=1) if quick else
                     dict(sizes=(10, 100, 1000), throughput_logs=100, base=8, repeats=2),
            # live: a run holds a start (crank at 0.2 s, analysed ~3.5 s later) from 5 s on
            "repeat": args.repeat if args.repeat is not None else 1 if quick else 3,
            "live_seconds": 5.0 if quick else 15.0}


# --------------------------------------------------------------------------- sections
def run_plant(cfg, tmp):
    from tools.bench.ecu import plant_speed
    return plant_speed(cfg["plant_starts"])


def run_ecu(cfg, tmp):
    from tools.bench import ecu as bench_ecu
    captured = []
    out = {"ticks": bench_ecu.tick_costs(starts=cfg["tick_starts"], capture=captured)}
    runs = [out["ticks"]] + [bench_ecu.tick_costs(starts=cfg["tick_starts"]) for _ in range(cfg["repeat"] - 1)]
    out["ticks_repeats"] = bench_ecu.tick_spread(runs)
    out["analysis"] = bench_ecu.analysis_times(captured, cfg["analysis_repeat"])
    out["cwt"] = bench_ecu.cwt_comparison(captured, cfg["cwt_repeat"])
    out["filler_capacity"] = bench_ecu.filler_capacity()
    out["wake_penalty"] = bench_ecu.wake_penalty(starts=cfg["tick_starts"])
    out["model_switch"] = bench_ecu.model_switch_cost()
    from tools.bench.auth import secoc_cost
    out["secoc"] = secoc_cost(cfg["secoc_frames"], cfg["secoc_repeat"])
    return out


# the bus section's ECU runs under SCHED_FIFO at this priority (where the OS refuses, the ECU
# says so and the figures are the default scheduler's: ecu_timing.sched_fifo is then null)
ECU_REALTIME_ARGS = ("--sched-fifo", "50")


def run_bus(cfg, tmp):
    """The ECU as deployed for real time (ECU_REALTIME_ARGS), then a shorter run under the
    default scheduler beside it (what the OS alone gives on this machine)."""
    from tools.bench.live import timing_run
    out = timing_run(cfg["bus_seconds"], ECU_REALTIME_ARGS)
    out["default_scheduler"] = timing_run(min(cfg["bus_seconds"], 60.0))
    return out


def run_live(cfg, tmp):
    from tools.bench.live import two_process_figures
    return two_process_figures((10.0, 1.0), cfg["live_seconds"], cfg["repeat"], ECU_REALTIME_ARGS)


def run_load(cfg, tmp):
    from tools.bench.live import load_run
    return load_run(cfg["load_rates"], cfg["load_seconds"], cfg["udp_rates"])


def run_flood(cfg, tmp):
    from tools.bench.flood import flood_run
    return flood_run(cfg["flood_rate"], cfg["flood_starts"])


def run_decode(cfg, tmp):
    import dbc
    from tools.bench.offline import decode_comparison
    return decode_comparison(tmp / "decode", cfg["frames"], str(dbc.DBC_PATH), cfg["cantools_frames"])


def run_analysis(cfg, tmp):
    from tools.bench.offline import offline_analysis
    return offline_analysis(tmp / "analysis", cfg["analysis_starts"])


def run_store(cfg, tmp):
    from tools.bench.store import store_write_cost
    return store_write_cost(tmp / "store", cfg["store_writes"])


def run_memory(cfg, tmp):
    from tools.bench.memory import rss_over_starts
    return rss_over_starts(cfg["memory_starts"])


def run_fleet(cfg, tmp):
    from tools.bench.fleet import fleet_scaling
    return fleet_scaling(tmp / "fleet", **cfg["fleet"])


NEEDS_BUS = {"bus", "live", "load", "flood"}


# ------------------------------------------------------------------------------ table
def _f(v, unit="", nd=2):
    if v is None:
        return "-"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        v = round(v, nd)
    return f"{v:,}{unit}" if isinstance(v, (int, float)) else f"{v}{unit}"


def _stats(d, unit=" ms"):
    return "-" if not d else " / ".join(_f(d.get(k), "", 3) for k in ("p50", "p99", "max")) + unit


def table(r: dict, cfg: dict) -> str:
    rows = []

    def row(section, metric, value):
        rows.append((section, metric, value))

    m = r.get("meta", {})
    mach = m.get("machine") or {}
    row("machine", f"{mach.get('cpu_model')}, {m.get('cpus')} logical cores, python {m.get('python')}, "
        f"numpy {mach.get('numpy')}; load average at start / end",
        f"{' '.join(f'{x:.2f}' for x in m.get('load_avg_start', ()))} / "
        f"{' '.join(f'{x:.2f}' for x in m.get('load_avg_end', ()))}")
    if m.get("steal_pct") is not None:
        row("machine", "CPU time stolen by the hypervisor over the whole run (/proc/stat steal; no guest "
            "scheduling class gets it back)", f"{m['steal_pct']} %")

    for key, res in r.items():
        if isinstance(res, dict) and ("error" in res or "skipped" in res) and key in SECTIONS:
            row(key, "(not measured)", res.get("skipped") or "error: " + res["error"])
    e = r.get("ecu", {})
    for cyc, t in (e.get("ticks") or {}).items():
        row("ecu", f"tick CPU p50/p99/max, {cyc} input ({t['frames']} frames, {t['ticks']} ticks): thread", _stats(t["cpu_ms"]))
        if t.get("process_cpu_ms"):
            row("ecu", f"  the same ticks: process CPU (all threads) p50/p99/max", _stats(t["process_cpu_ms"]))
        row("ecu", f"tick wall p50/p99/max, {cyc} input; ticks over 20 ms", _stats(t["wall_ms"]) + f"; {t['overruns']}")
        row("ecu", f"  without the {len(t['report_tick_cpu_ms'])} report ticks: CPU p50/p99/max; report ticks",
            _stats(t["cpu_ms_without_report_ticks"]) + "; " + ", ".join(f"{c:.1f}" for c in t["report_tick_cpu_ms"]) + " ms")
    for cyc, t in (e.get("ticks_repeats") or {}).items():
        mmm = lambda d: " / ".join(_f(d[q], "", 3) for q in ("min", "median", "max")) + " ms"
        row("ecu", f"tick p99 at {cyc} input, min / median / max of {t['runs']} runs: thread CPU; process CPU; wall",
            f"{mmm(t['cpu_ms_p99'])}; {mmm(t['process_cpu_ms_p99'])}; {mmm(t['wall_ms_p99'])}")
    a = e.get("analysis") or {}
    if "p50" in a:
        row("ecu", f"post-start analysis ({a['samples']} samples at {a['rate_hz']:g} Hz) p50/p99/max", _stats(a))
    for name, c in (e.get("cwt") or {}).items():
        row("ecu", f"CWT {name}, {c['scales']} scales: ecu.cwt vs pywt.cwt(fft)",
            f"{c['ecu_cwt_ms']:.3f} ms vs {c['pywt_cwt_fft_ms']:.3f} ms ({c['speedup']}x)")
    fc = e.get("filler_capacity") or {}
    if fc:
        row("ecu", "in-process input capacity (CPU per filler frame)",
            f"{_f(fc['capacity_frames_per_s'])} frames/s ({fc['filler_us_per_frame']} us/frame)")
    wp = e.get("wake_penalty") or {}
    if wp:
        row("ecu", f"the same ticks ({wp['input_ms']:g} ms input) back to back vs after a {wp['idle_ms']:g} ms sleep "
                   "each (as live): thread CPU p50/p99/max",
            f"{_stats(wp['back_to_back_ms'])} vs {_stats(wp['after_sleep_ms'])} "
            f"({wp['ratio_p50']}x / {wp['ratio_p99']}x)")
    ms = e.get("model_switch") or {}
    if ms:
        row("ecu", "ESKF adopts learned model (report tick): default BLAS threads vs OPENBLAS_NUM_THREADS=1",
            f"{_f(ms.get('default_blas_threads_ms'), ' ms', 3)} vs {_f(ms.get('openblas_1_thread_ms'), ' ms', 3)} "
            f"process CPU (all threads); calling thread only {_f(ms.get('default_blas_threads_thread_ms'), '', 3)} "
            f"vs {_f(ms.get('openblas_1_thread_thread_ms'), ' ms', 3)}")
    sc = e.get("secoc") or {}
    if "skipped" in sc:
        row("ecu", "SecOC (--fd --auth) cost per frame", "not measured: " + sc["skipped"])
    elif sc:
        row("ecu", f"{sc['profile']}: CPU per frame, sign / verify",
            f"{sc['sign_us_per_frame']} / {sc['verify_us_per_frame']} us")
        row("ecu", f"ECU input path (accept + pairing, {sc['input_path_frames']} plant frames): plain / SecOC",
            f"{sc['ecu_input_us_per_frame_plain']} / {sc['ecu_input_us_per_frame_secoc']} us per frame")
    b = r.get("bus", {})
    if b.get("timing"):
        et = b.get("ecu_timing") or {}
        row("bus", f"ECU {' '.join(b.get('ecu_args') or [])} for {_f(b.get('seconds'), ' s', 0)}: scheduler",
            (f"SCHED_FIFO {et['sched_fifo']}" if et.get("sched_fifo") else "default (SCHED_FIFO refused: "
             + "; ".join(b.get("ecu_warnings") or ["?"]) + ")") + f", send-point spin {et.get('spin_ms')} ms, gc {et.get('gc')}")
    for name, t in (b.get("timing") or {}).items():
        row("bus", f"{name} period p50/p99/max (nominal {t['nominal_ms']:g} ms)", _stats(t["period_ms"]))
        row("bus", f"{name} jitter p50/p99/max; drift", _stats(t["jitter_ms"]) +
            f"; {t['drift_ms_per_10min']:+.2f} +-{t['drift_2sigma_ms_per_10min']:.2f} ms/10 min; {t['missing']} missing"
            + (f"; {t['periods_off_over_0_5ms']} of {t['periods']} periods off by > 0.5 ms" if "periods" in t else ""))
    if b.get("timing"):
        row("bus", "anchor", ANCHOR)
        s = b.get("ecu_stopped") or {}
        row("bus", "live ECU ticks / overruns / tick wall p99 / max",
            f"{s.get('ticks')} / {s.get('overruns')} / {_f(s.get('tick_ms_p99'), ' ms')} / {_f(s.get('tick_ms_max'), ' ms')}")
        row("bus", "ECU's own view: wake-up after deadline p99 / max; send after send point p99 / max; steal",
            f"{_f(s.get('wake_late_ms_p99'), '', 3)} / {_f(s.get('wake_late_ms_max'), ' ms', 3)}; "
            f"{_f(s.get('send_late_ms_p99'), '', 3)} / {_f(s.get('send_late_ms_max'), ' ms', 3)}; "
            f"{_f(b.get('steal_pct'), ' %', 2)}")
        d = b.get("default_scheduler") or {}
        for name in ("EcuTorqueEstimate", "EcuStatus"):
            t = (d.get("timing") or {}).get(name)
            if t:
                row("bus", f"  beside it, the default scheduler ({_f(d.get('seconds'), ' s', 0)}): {name} jitter p50/p99/max",
                    _stats(t["jitter_ms"]))
        ds = d.get("ecu_stopped") or {}
        if ds:
            row("bus", "  default scheduler: wake-up after deadline p99 / max; send after send point p99 / max",
                f"{_f(ds.get('wake_late_ms_p99'), '', 3)} / {_f(ds.get('wake_late_ms_max'), ' ms', 3)}; "
                f"{_f(ds.get('send_late_ms_p99'), '', 3)} / {_f(ds.get('send_late_ms_max'), ' ms', 3)}")
        row("bus", "ECU peak RSS (VmHWM)", _f(b.get("ecu_rss_mb"), " MB"))
        st = b.get("startup") or {}
        row("startup", "ECU spawn -> ready line / first frame", f"{_f(st.get('ecu_ready_s'), ' s', 3)} / {_f(st.get('ecu_first_frame_s'), ' s', 3)}")
        row("startup", "plant spawn -> ready line / first frame", f"{_f(st.get('plant_ready_s'), ' s', 3)} / {_f(st.get('plant_first_frame_s'), ' s', 3)}")
    lv = r.get("live", {})
    for cyc, x in lv.items() if isinstance(lv, dict) and "skipped" not in lv and "error" not in lv else ():
        sp, n = x["spread"], x["repeat"]
        mmm = lambda k, unit=" ms": "-" if not sp.get(k) else \
            " / ".join(_f(sp[k][q], "", 3) for q in ("min", "median", "max")) + unit
        inproc = get(r, "ecu", "ticks", cyc, "wall_ms")
        label = f"{cyc} input, plant + ECU {' '.join(x['ecu_args'])} as two processes, {n} x {x['seconds']:g} s"
        row("live", f"{label}: min / median / max over the runs of", "")
        row("live", "  tick wall p50", mmm("tick_ms_p50") + (f"  (in-process {_f(inproc['p50'], ' ms', 3)})" if inproc else ""))
        row("live", "  tick wall p99", mmm("tick_ms_p99") + (f"  (in-process {_f(inproc['p99'], ' ms', 3)})" if inproc else ""))
        row("live", "  tick wall max", mmm("tick_ms_max") + (f"  (in-process {_f(inproc['max'], ' ms', 3)})" if inproc else ""))
        row("live", "  tick CPU p99 (ECU thread)", mmm("tick_cpu_ms_p99"))
        row("live", "  prewarm CPU p99 (ECU thread, before each tick; ecu.service.PREWARM_S)", mmm("prewarm_cpu_ms_p99"))
        row("live", "  frames taken in between ticks: CPU p99 per period (ECU thread; ecu.service EcuService._idle)",
            mmm("idle_rx_cpu_ms_p99"))
        row("live", "  overruns", mmm("overruns", ""))
        row("live", "  post-start analysis, the run's longest", mmm("analysis_ms_max"))
        for name in ("EcuTorqueEstimate", "EcuStatus"):
            row("live", f"  {name} jitter p99", mmm(f"{name}_jitter_ms_p99"))
    ld = r.get("load", {})
    for s in ld.get("ecu") or []:
        again = s.get("first_try")
        row("load", f"ECU at {_f(s['sent_rate'])} frames/s sent", f"lost {s['lost']}, overruns {s['overruns']}, "
            f"tick p99 {_f(s['tick_ms_p99'], ' ms')}, {'ok' if s['ok'] else 'FAIL'}" +
            (f" (retried: first run lost {again['lost']}, overruns {again['overruns']})" if again else ""))
    for s in ld.get("udp") or []:
        row("load", f"bare udp_multicast receiver at {_f(s['sent_rate'])} frames/s",
            f"lost {s['lost']} of {_f(s['sent'])}; python-can recv {s.get('recv_cpu_us_per_frame')} us CPU/frame")
    if ld.get("ecu"):
        row("load", "ECU clean up to (below its first failed step); udp_multicast first loss",
            f"{_f(ld.get('ecu_max_ok_rate'))} frames/s; {_f(ld.get('udp_first_loss_rate'))} frames/s "
            "(saturated classical CAN at 1 Mbit/s: ~7,400 worst case, ~8,750 typical)")
    fl = r.get("flood", {})
    if "overruns" in fl:
        row("flood", f"valid-CRC EngineData flood at {_f(fl['flood_rate'])} frames/s ({_f(fl['flood_sent'])} sent): shed",
            _f(fl.get("shed")))
        row("flood", "ECU ticks / overruns / of them not starved; tick CPU p99 / max",
            f"{fl['ticks']} / {fl['overruns']} / {fl['overruns_not_starved']}; "
            f"{_f(fl.get('tick_cpu_ms_p99'), ' ms')} / {_f(fl.get('tick_cpu_ms_max'), ' ms')}")
        row("flood", "plant starts / reported / learned / aborted",
            f"{fl['plant_starts']} / {fl['reports']} / {fl['learned']} / {fl['aborted']}")
    d = r.get("decode", {})
    if "tools_decode" in d:
        row("decode", "log", f"{d['frames']:,} frames, {d['log_mb']} MB candump -L")
        for key, label in (("tools_decode", "python -m tools.decode"), ("logreader_script", "LogReader + decode_message + csv"),
                           ("cantools_cli", "cantools decode CLI")):
            x = d[key]
            row("decode", f"{label}: frames/s wall (per CPU s); peak RSS",
                f"{_f(x['frames_per_s'])} ({_f(x['frames_per_cpu_s'])}); {x['max_rss_mb']} MB"
                + (f" [{x['frames']:,} frames]" if key == "cantools_cli" else ""))
        row("decode", "speed-up tools.decode vs script: CPU time / wall", f"{d['speedup_cpu']}x / {d['speedup_wall']}x")
        row("decode", "identical CSV files", f"{_f(d['identical_csv']['same'])} ({d['identical_csv']['files']} files, "
            f"{d['identical_csv']['bytes']:,} bytes)")
        fc, bd = d.get("fixed_costs", {}), d.get("breakdown", {})
        row("decode", "fixed: python start / imports / whole run on 1 frame",
            f"{_f(fc.get('python_start_s'), ' s', 3)} / {_f(fc.get('import_tools_decode_s'), ' s', 3)} / {_f(fc.get('decode_1_frame_s'), ' s', 3)}")
        row("decode", "CPU split: parse / decode+format / CSV assembly+write",
            f"{_f(bd.get('parse_cpu_s'), ' s', 3)} / {_f(bd.get('decode_format_cpu_s'), ' s', 3)} / {_f(bd.get('csv_write_cpu_s'), ' s', 3)}")
        q = d.get("tools_decode_quarter_log") or {}
        row("decode", "tools.decode peak RSS: full log vs quarter log", f"{d['tools_decode']['max_rss_mb']} MB vs {q.get('max_rss_mb')} MB")
    an = r.get("analysis", {})
    if "analysis" in an:
        x = an["analysis"]
        row("analysis", f"{an['tool']}", f"{an['starts']} starts: {x['wall_s']} s, {an['s_per_start']} s/start, "
            f"peak RSS {x['max_rss_mb']} MB, {x.get('reports')} reports")
        if an.get("cpu_ms_per_added_start") is not None:
            row("analysis", "CPU per start: the whole run / beyond a 1-start log's run (the fixed cost)",
                f"{an['cpu_ms_per_start']} / {an['cpu_ms_per_added_start']} ms "
                f"({an['cpu_s_one_start_log']:.2f} s for the 1-start log)")
        row("analysis", "python -m plant --log (writing that log)", f"{an['plant_log']['wall_s']} s for {an['log_frames']:,} frames")
    st = r.get("store", {})
    if "write_wall_ms" in st:
        row("store", f"write one start at {st['rows']:,} rows ({st['writes']} writes, WAL, synchronous=NORMAL): "
            "wall p50/p99/max",
            _stats(st["write_wall_ms"]))
        row("store", "  the same writes: CPU p50/p99/max", _stats(st["write_cpu_ms"]))
        if "full_write_wall_ms" in st:
            row("store", "  synchronous=FULL (an fsync per write): wall p50/p99/max; CPU p99",
                _stats(st["full_write_wall_ms"]) + f"; {_f(st['full_write_cpu_ms']['p99'], ' ms', 3)}")
        row("store", "open (lock, quick_check, learned view); history built with executemany; size",
            f"{_f(st['open_s'], ' s', 3)}; {_f(st['build_s'], ' s')}; {_f(st['db_mb'], ' MB')}")
    mem = r.get("memory", {})
    if "peak_rss_mb_at_end" in mem:
        row("memory", f"ECU pipeline peak RSS after 10 / {mem['starts']:,} starts (ring of "
            f"{mem['keep_reports']} reports)", f"{mem['peak_rss_mb_after_10']} / {mem['peak_rss_mb_at_end']} MB: "
            f"+{mem['growth_mb']} MB, {mem['growth_kb_per_start']} KB per start (current RSS "
            f"+{mem.get('rss_growth_mb')} MB); {mem['wall_s']} s")
    p = r.get("plant", {})
    if "x_realtime" in p:
        row("plant", f"simulated s per wall s (step {p['step_ms']} ms)", f"{p['x_realtime']}x ({p['simulated_s']} s in "
            f"{p['run_wall_s']} s; set-up {p['setup_s']} s)")
    from tools.bench.fleet import table_rows as fleet_rows
    rows += fleet_rows(r.get("fleet", {}))
    for t in r.get("targets", []):
        status = target_status(t)
        row("target", t["target"], f"{status}: {_f(t['figure'])}" + (f" ({t['note']})" if t.get("note") else ""))
    w1 = max(len(s) for s, _, _ in rows) if rows else 5
    w2 = max(len(m) for _, m, _ in rows) if rows else 5
    lines = [f"{'section':<{w1}}  {'metric':<{w2}}  value", "-" * (w1 + w2 + 40)]
    lines += [f"{s:<{w1}}  {m:<{w2}}  {v}" for s, m, v in rows]
    return "\n".join(lines)


# -------------------------------------------------------------------------------- main
def _meta(args, cfg) -> dict:
    from tools.bench.machine import describe
    argv = sys.argv[1:] if args._argv is None else list(args._argv)
    return {"command": " ".join(["python -m tools.bench", *argv]),
            "mode": "quick" if args.quick else "long" if args.long else "default", "config": cfg,
            "python": platform.python_version(), "cpus": os.cpu_count(), "machine": describe(argv),
            "load_avg_start": os.getloadavg(), "started": time.strftime("%Y-%m-%d %H:%M:%S", time.gmtime()),
            "multicast": _bus_ok()}


def _bus_ok() -> bool:
    from tools.bench.live import multicast_allowed
    return multicast_allowed()


def parse_args(argv=None):
    p = argparse.ArgumentParser(prog="python -m tools.bench", description=__doc__.split("\n\n")[0])
    mode = p.add_mutually_exclusive_group()
    mode.add_argument("--quick", action="store_true", help="smoke run: small sizes, seconds")
    mode.add_argument("--long", action="store_true", help="10-minute bus run (drift), 2,000,000-frame decode")
    p.add_argument("--frames", type=int, metavar="N", help="frames of the decode log (default 1,000,000)")
    p.add_argument("--seconds", type=float, metavar="S", help="bus timing run length (default 15, --long 600)")
    p.add_argument("--only", metavar="SECTION,...", help="comma-separated subset of: " + ",".join(SECTIONS))
    p.add_argument("--repeat", type=int, metavar="N", help="live two-process runs per input cycle: min / median / "
                   "max over N (default 3, --quick 1)")
    p.add_argument("--json", metavar="PATH", help="write all figures as JSON (with the machine's description)")
    p.add_argument("--readme", nargs="?", const=str(README), metavar="PATH",
                   help="rewrite the table between the bench-table markers of the README (default: the "
                        "repository's README.md) with this run's table, its command and machine")
    p.add_argument("--keep", metavar="DIR", help="keep the generated logs and outputs in DIR")
    args = p.parse_args(argv)
    args._argv = argv
    only = SECTIONS if not args.only else tuple(s.strip() for s in args.only.split(","))
    bad = [s for s in only if s not in SECTIONS]
    if bad or (args.frames is not None and args.frames < 100) or (args.seconds is not None and args.seconds < 1):
        p.error(f"bad --only {bad}" if bad else "--frames must be >= 100 and --seconds >= 1")
    if args.repeat is not None and not 1 <= args.repeat <= 100:
        p.error("--repeat must be between 1 and 100")
    if args.readme is not None:      # before the run: a README without the markers fails in a second
        from tools.bench.readme import ReadmeError, rewrite
        try:
            rewrite(Path(args.readme).read_text(encoding="utf-8"), "")
        except (OSError, ReadmeError) as exc:
            p.error(f"--readme {args.readme}: {exc}")
    args.sections = only
    return args


def main(argv=None) -> int:
    args = parse_args(argv)
    cfg = _config(args)
    tmp = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="bench_"))
    tmp.mkdir(parents=True, exist_ok=True)
    from tools.bench.machine import cpu_times, steal_pct
    results = {"meta": _meta(args, cfg)}
    cpu_start = cpu_times()
    runners = {"plant": run_plant, "ecu": run_ecu, "bus": run_bus, "live": run_live, "load": run_load,
               "flood": run_flood,
               "decode": run_decode, "analysis": run_analysis, "store": run_store,
               "memory": run_memory, "fleet": run_fleet}
    try:
        for name in SECTIONS:
            if name not in args.sections:
                results[name] = {"skipped": "not selected (--only)"}
                continue
            if name in NEEDS_BUS and not results["meta"]["multicast"]:
                results[name] = {"skipped": "udp_multicast needs a private network namespace "
                                            "(../shared/tools/in-private-netns) or CAN_ALLOW_MULTICAST=1"}
                continue
            print(f"bench: {name} ...", file=sys.stderr, flush=True)
            t0 = time.perf_counter()
            try:
                results[name] = runners[name](cfg, tmp)
            except Exception as exc:  # noqa: BLE001 - one section failing must not lose the rest
                results[name] = {"error": f"{type(exc).__name__}: {' '.join(str(exc).split())[:500]}",
                                 "traceback": traceback.format_exc(limit=5)}
            results[name + "_seconds"] = round(time.perf_counter() - t0, 1)
    finally:
        if not args.keep:
            shutil.rmtree(tmp, ignore_errors=True)
    results["meta"]["load_avg_end"] = os.getloadavg()
    results["meta"]["steal_pct"] = steal_pct(cpu_start, cpu_times())
    results["targets"] = targets(results, cfg)
    text = table(results, cfg)
    print(text)
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=1, default=str))
    if args.readme is not None:
        from tools.bench.readme import block, rewrite
        path = Path(args.readme)
        path.write_text(rewrite(path.read_text(encoding="utf-8"), block(text, results["meta"])), encoding="utf-8")
        print(f"bench: table written into {path}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
