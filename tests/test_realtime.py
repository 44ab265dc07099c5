"""ecu.realtime: the send point's wait and the quiet garbage collector, on the real clock and
the real collector; the ECU's real-time options' bad values (one error line, exit 2)."""
import gc
import subprocess
import sys
import time
from pathlib import Path

import pytest

from ecu.realtime import DeadlineWait, QuietCollector

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("spin_s", [0.0, 0.001])
def test_the_wait_never_ends_before_its_deadline(spin_s):
    wait = DeadlineWait(spin_s=spin_s)
    for ahead in (0.0005, 0.002, 0.004):
        deadline = time.monotonic() + ahead
        waited = wait(deadline)
        assert time.monotonic() >= deadline and waited > 0
    assert wait(time.monotonic() - 0.01) == 0.0          # a passed deadline: no wait at all


def test_the_quiet_collector_runs_only_when_called_and_what_is_due():
    enabled = gc.isenabled()
    qc = QuietCollector()
    qc.start()
    try:
        assert not gc.isenabled()
        gc.collect()
        assert qc.collect() == -1                         # nothing allocated since: none due
        junk = []
        for _ in range(3 * qc.thresholds[0]):             # cyclic garbage past generation 0's threshold
            a = []
            a.append(a)
            junk.append(a)
        del junk, a
        assert gc.get_count()[0] >= qc.thresholds[0]
        assert qc.collect() >= 0 and gc.get_count()[0] < qc.thresholds[0]
        assert sum(qc.collections) == 1
    finally:
        qc.stop()
    assert gc.isenabled() == enabled


@pytest.mark.parametrize("args,message", [(["--sched-fifo", "0"], "--sched-fifo must be between 1 and 99"),
                                          (["--spin-ms", "15"], "--spin-ms must be between 0 and half"),
                                          (["--sched-fifo", "5", "--cpus", "x"], "--cpus: not a comma-separated")])
def test_bad_real_time_options_are_one_error_line(args, message):
    r = subprocess.run([sys.executable, "-m", "ecu", *args], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and r.stderr.startswith(f"error: {message}") and "Traceback" not in r.stderr
