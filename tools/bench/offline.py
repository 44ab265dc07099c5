"""Offline figures for tools.bench: log decoding against the usual scripts, long-log analysis.

Every tool runs as its own subprocess; ``os.wait4`` gives that child's CPU time and peak RSS.

    python -m tools.bench.offline analyze LOG     # the in-process pipeline over a log (JSON)
"""
from __future__ import annotations

import filecmp
import json
import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
PY = sys.executable


# A small launcher forks the measured command: a child forked from this (big) process would
# report this process's RSS as its peak (Linux keeps the high-water mark across exec).
_LAUNCHER = """
import os, resource, sys, time
t0 = time.perf_counter()
fd = int(sys.argv[1])
pid = os.fork()
if pid == 0:
    os.close(fd)
    os.execvp(sys.argv[2], sys.argv[2:])
_, status = os.waitpid(pid, 0)
wall = time.perf_counter() - t0
ru = resource.getrusage(resource.RUSAGE_CHILDREN)
os.write(fd, ("%d %.6f %.6f %d" % (os.waitstatus_to_exitcode(status), wall, ru.ru_utime + ru.ru_stime,
                                   ru.ru_maxrss)).encode())
"""


def run_child(cmd, stdin=None, stdout=None, stderr=None, cwd=ROOT) -> dict:
    """Run cmd; wall s, CPU s (user+sys) and peak RSS (MB) of that command alone."""
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")]))}
    r, w = os.pipe()
    p = subprocess.Popen([PY, "-S", "-c", _LAUNCHER, str(w), *map(str, cmd)], cwd=cwd, env=env, stdin=stdin,
                         stdout=stdout or subprocess.DEVNULL, stderr=stderr or subprocess.DEVNULL,
                         pass_fds=(w,))
    os.close(w)
    p.wait()
    with os.fdopen(r) as f:
        rc, wall, cpu, rss = f.read().split()
    return {"rc": int(rc), "wall_s": round(float(wall), 3), "cpu_s": round(float(cpu), 3),
            "max_rss_mb": round(int(rss) / 1024, 1)}


def _rate(frames, res):
    res["frames_per_s"] = int(frames / res["wall_s"]) if res["wall_s"] else None
    res["frames_per_cpu_s"] = int(frames / res["cpu_s"]) if res["cpu_s"] else None
    return res


def decode_comparison(tmp: Path, n_frames: int, dbc_path: str, cantools_frames: int | None = None) -> dict:
    """tools.decode vs the per-frame LogReader + decode_message + csv script vs cantools decode."""
    from tools.bench import logs as bench_logs

    tmp.mkdir(parents=True, exist_ok=True)
    log = tmp / "bench.log"
    t0 = time.perf_counter()
    frames = bench_logs.traffic(n_frames)
    size = bench_logs.write_candump(log, frames)
    out = {"frames": n_frames, "log_mb": round(size / 2 ** 20, 1), "generate_s": round(time.perf_counter() - t0, 2)}
    err = open(tmp / "decode.err", "wb")
    out["tools_decode"] = _rate(n_frames, run_child([PY, "-m", "tools.decode", str(log), "--dbc", dbc_path,
                                                     "--out", str(tmp / "fast"), "-q"], stderr=err))
    err.close()
    out["tools_decode"]["stats"] = (tmp / "decode.err").read_text().strip().splitlines()[-1:]
    out["logreader_script"] = _rate(n_frames, run_child([PY, "-m", "tools.bench.baseline", str(log), dbc_path,
                                                         str(tmp / "slow")]))
    names = sorted(p.name for p in (tmp / "slow").glob("*.csv"))
    same = names == sorted(p.name for p in (tmp / "fast").glob("*.csv")) and bool(names) and all(
        filecmp.cmp(tmp / "slow" / n, tmp / "fast" / n, shallow=False) for n in names)
    out["identical_csv"] = {"same": same, "files": len(names),
                            "bytes": sum((tmp / "fast" / n).stat().st_size for n in names)}
    n_ct = min(n_frames, cantools_frames or n_frames)
    part = log if n_ct == n_frames else _head(log, tmp / "cantools.log", n_ct)
    with open(part, "rb") as f:
        out["cantools_cli"] = _rate(n_ct, run_child([PY, "-m", "cantools", "decode", "-c", "-s", dbc_path], stdin=f))
    out["cantools_cli"]["frames"] = n_ct
    quarter = _head(log, tmp / "quarter.log", max(1, n_frames // 4))
    out["tools_decode_quarter_log"] = _rate(n_frames // 4, run_child(
        [PY, "-m", "tools.decode", str(quarter), "--dbc", dbc_path, "--out", str(tmp / "q"), "-q"]))
    fast, slow = out["tools_decode"], out["logreader_script"]
    out["speedup_wall"] = round(slow["wall_s"] / fast["wall_s"], 2)
    out["speedup_cpu"] = round(slow["cpu_s"] / fast["cpu_s"], 2)
    out["fixed_costs"] = fixed_costs(tmp, dbc_path)
    out["breakdown"] = json.loads(subprocess.run([PY, "-m", "tools.bench.offline", "breakdown", str(log), dbc_path,
                                                  str(tmp / "bd")], cwd=ROOT, capture_output=True, text=True,
                                                 env={**os.environ, "PYTHONPATH": str(ROOT)}).stdout or "{}")
    return out


def _head(src: Path, dst: Path, lines: int) -> Path:
    with open(src, "rb") as f, open(dst, "wb") as g:
        for _, line in zip(range(lines), f):
            g.write(line)
    return dst


def fixed_costs(tmp: Path, dbc_path: str) -> dict:
    """Interpreter start, imports, and a whole tools.decode run on a 1-frame log."""
    one = tmp / "one.log"
    one.write_text("(1700000000.000000) can0 100#0000000000000000\n")
    return {"python_start_s": run_child([PY, "-c", "pass"])["wall_s"],
            "import_tools_decode_s": run_child([PY, "-c", "import tools.decode, tqdm"])["wall_s"],
            "decode_1_frame_s": run_child([PY, "-m", "tools.decode", str(one), "--dbc", dbc_path,
                                           "--out", str(tmp / "one"), "-q"])["wall_s"]}


def breakdown(log: str, dbc_path: str, out: str) -> dict:
    """In-process split of a tools.decode run: parse, decode + format, CSV assembly + write."""
    from tools.decode import CsvSink, LogDecoder, load_database
    from tools.logio.readers import LogSource

    class _Drop:
        def write(self, *a):
            pass

        def close(self):
            pass

    db = load_database(dbc_path)
    t0 = time.process_time()
    for _ in LogSource([log]):
        pass
    t1 = time.process_time()
    dec = LogDecoder(db, _Drop())
    for chunk in LogSource([log]):
        dec.feed(chunk)
    t2 = time.process_time()
    Path(out).mkdir(parents=True, exist_ok=True)
    sink = CsvSink(Path(out))
    dec = LogDecoder(db, sink)
    for chunk in LogSource([log]):
        dec.feed(chunk)
    sink.close()
    t3 = time.process_time()
    return {"parse_cpu_s": round(t1 - t0, 3), "decode_format_cpu_s": round(t2 - t1 - (t1 - t0), 3),
            "csv_write_cpu_s": round(t3 - t2 - (t2 - t1), 3), "total_cpu_s": round(t3 - t2, 3)}


def offline_analysis(tmp: Path, starts: int) -> dict:
    """A plant log with many starts (python -m plant --log), analysed offline."""
    tmp.mkdir(parents=True, exist_ok=True)
    log = tmp / "starts.log"
    plant = run_child([PY, "-m", "plant", "--log", str(log), "--starts", str(starts)])
    out = {"starts": starts, "log_frames": sum(1 for _ in open(log, "rb")), "plant_log": plant}
    res = None
    if (ROOT / "tools" / "analyze.py").exists():
        # the least CPU of 3 runs (of 1 for a quick run): as the 1-start log's fixed cost below, so
        # that the CPU a start adds is not the difference of one busy and one quiet run
        runs = [run_child([PY, "-m", "tools.analyze", str(log), "--json", str(tmp / "analyze.json"), "-q"])
                for _ in range(3 if starts > 2 else 1)]
        res = min(runs, key=lambda r: (r["rc"] != 0, r["cpu_s"]))
        out["runs_cpu_s"] = [r["cpu_s"] for r in runs]
        out["tool"] = "python -m tools.analyze"
        if res["rc"] != 0:
            out["tools_analyze_failed"], res = res, None
        else:
            try:
                found = json.loads((tmp / "analyze.json").read_text())
                starts_found = found.get("starts") if isinstance(found, dict) else found
                res["reports"] = len(starts_found) if isinstance(starts_found, list) else None
            except (OSError, ValueError, AttributeError):
                res["reports"] = None
    if res is None:
        res_file = tmp / "analyze.json"
        with open(res_file, "w") as f:
            res = run_child([PY, "-m", "tools.bench.offline", "analyze", str(log)], stdout=f)
        out["tool"] = "in-process pipeline (tools.bench.offline analyze; tools.analyze not present)"
        res.update(json.loads(res_file.read_text() or "{}"))
    out["analysis"] = res
    out["s_per_start"] = round(res["wall_s"] / starts, 4)
    out["cpu_ms_per_start"] = round(1e3 * res["cpu_s"] / starts, 2)
    if out.get("tool") == "python -m tools.analyze" and starts > 1:
        # issue 18.5's figure: the CPU a start adds, beyond the fixed cost of a run (interpreter,
        # imports, first calls) that a 1-start log of the same plant measures
        one = tmp / "one_start.log"
        run_child([PY, "-m", "plant", "--log", str(one), "--starts", "1"])
        # the fixed cost is the least of 3 runs: one run's varied by 0.4 s on a loaded machine (a
        # 20-start log's figure then by 20 ms a start)
        runs = [run_child([PY, "-m", "tools.analyze", str(one), "-q"]) for _ in range(3)]
        fixed = min(runs, key=lambda r: (r["rc"] != 0, r["cpu_s"]))
        if fixed["rc"] == 0:
            out["cpu_s_one_start_log"] = fixed["cpu_s"]
            out["cpu_ms_per_added_start"] = round(1e3 * (res["cpu_s"] - fixed["cpu_s"]) / (starts - 1), 2)
    return out


def analyze(log: str) -> dict:
    """ecu.frames + ecu.pipeline over a log, as the live ECU would see it."""
    from ecu.frames import InputDecoder
    from ecu.pipeline import EcuPipeline, StartReport
    from tools.logio.readers import iter_can_messages

    t0 = time.perf_counter()
    dec = InputDecoder()
    pipe = EcuPipeline(cycle_s=dec.cycle_s)
    reports = frames = 0
    for msg in iter_can_messages([log]):
        dec.accept(msg, msg.timestamp)
        frames += 1
        if frames % 8 == 0:
            for sample in dec.pop_samples():
                reports += sum(isinstance(e, StartReport) for e in pipe.feed(sample))
    for sample in dec.pop_samples():
        reports += sum(isinstance(e, StartReport) for e in pipe.feed(sample))
    return {"frames": frames, "reports": reports, "in_process_s": round(time.perf_counter() - t0, 3)}


if __name__ == "__main__":
    if sys.argv[1] == "analyze":
        print(json.dumps(analyze(sys.argv[2])))
    elif sys.argv[1] == "breakdown":
        print(json.dumps(breakdown(*sys.argv[2:5])))
