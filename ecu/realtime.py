"""The ECU process's real-time edge: precise waits for the send deadlines, the garbage
collector off the timing path, and (``--realtime``) SCHED_FIFO and locked memory.

Nothing here computes: each function changes how the OS and the interpreter treat this
process and says what it could and could not do, so that ``python -m ecu`` can print it.
"""
from __future__ import annotations

import ctypes
import ctypes.util
import gc
import os
import time

# Linux prctl(2) option: the kernel may defer a timer wake-up by this "slack" (default 50 µs)
# to batch wake-ups; 1 ns asks for the deadline itself.
PR_SET_TIMERSLACK = 29
TIMER_SLACK_NS = 1
# mlockall(2) flags: the pages of the mappings there are now and later stay in RAM once touched
# (no swap-out, no major fault on the timing path); ONFAULT (Linux 4.4) locks a page when it is
# first touched instead of populating every mapping at once (that took the ECU's VmHWM from
# 66 to 425 MB: the reserved heap and stacks)
MCL_CURRENT, MCL_FUTURE, MCL_ONFAULT = 1, 2, 4
# the coarse sleep ends this long before the deadline, the rest is spun on the clock (tuning
# knob; the spin costs at most this much CPU per send).  With the send point 2 ms after the tick's
# deadline (ecu.service.SEND_OFFSET_S), 2 ms means no sleep between the tick and its sends: a
# send is late only where the tick itself woke over ~1.5 ms late.  10-minute runs of
# `tools.bench --only bus --seconds 600` on the shared 2-core machine (2026-12-20), SCHED_FIFO:
# 1 ms, 0.65 % steal: the ECU woke p99 0.88 ms late, sends p99 0.74 ms after their point,
# EcuTorqueEstimate / EcuStatus jitter p99 0.76 / 0.94 ms (another at 0.11 % steal: 0.07 /
# 0.11); 2 ms, 0.21 % steal: woke p99 1.11 ms late, yet sends p99 0.27 ms, jitter 0.09 / 0.20.
# Under the default scheduler the ECU woke p99 1.5-4 ms late at other times, which no spin
# of this size covers.
SPIN_S = 0.002


def _libc():
    return ctypes.CDLL(ctypes.util.find_library("c") or None, use_errno=True)


def set_timer_slack(ns: int = TIMER_SLACK_NS) -> bool:
    """The calling thread's timer slack (prctl PR_SET_TIMERSLACK); False where it failed."""
    try:
        return _libc().prctl(PR_SET_TIMERSLACK, ctypes.c_ulong(ns), 0, 0, 0) == 0
    except (OSError, AttributeError):
        return False


class DeadlineWait:
    """Wait until an absolute deadline of ``clock``: a coarse ``sleep`` to ``spin_s`` before
    it, then a spin on ``clock`` (time.sleep's own absolute clock_nanosleep wakes the thread
    only when the scheduler runs it, on a loaded machine up to ms late; the spin is on CPU
    already when the deadline comes).  ``spin_s`` 0: sleep only."""

    def __init__(self, clock=time.monotonic, sleep=time.sleep, spin_s: float = SPIN_S):
        self.clock, self.sleep, self.spin_s = clock, sleep, spin_s

    def __call__(self, deadline: float) -> float:
        """Returns the seconds waited (0 when the deadline had passed)."""
        clock = self.clock
        t0 = now = clock()
        if now >= deadline:
            return 0.0
        coarse = deadline - self.spin_s - now
        if coarse > 0:
            self.sleep(coarse)
        if self.spin_s > 0:
            while clock() < deadline:
                pass
        return clock() - t0


class QuietCollector:
    """The cyclic garbage collector off the timing path: automatic collection disabled, and
    ``collect()`` (called right after a tick's sends, with most of the period ahead) runs the
    generation the interpreter itself would have run, from the same allocation counts and
    thresholds.  ``freeze()`` moves everything alive now (imports, warmed matrices) out of
    every later collection."""

    def __init__(self):
        self.thresholds = gc.get_threshold()
        self.collections = [0, 0, 0]
        self.enabled_before = gc.isenabled()

    def freeze(self) -> None:
        gc.collect()
        gc.freeze()

    def start(self) -> None:
        gc.disable()

    def collect(self) -> int:
        """Generation collected (-1: none due)."""
        c0, c1, c2 = gc.get_count()
        t0, t1, t2 = self.thresholds
        if c0 < t0:
            return -1
        gen = 2 if c2 >= t2 and c1 >= t1 else 1 if c1 >= t1 else 0
        gc.collect(gen)
        self.collections[gen] += 1
        return gen

    def stop(self) -> None:
        if self.enabled_before:
            gc.enable()


def make_realtime(priority: int, cpus: set[int] | None = None) -> list[str]:
    """SCHED_FIFO at ``priority``, memory locked as touched (mlockall), optionally pinned to ``cpus``.
    Returns one warning line per step the OS refused (the ECU then runs without it)."""
    warnings = []
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except (PermissionError, OSError, AttributeError) as exc:
        warnings.append(f"SCHED_FIFO {priority} not permitted ({exc}); running under the default scheduler "
                        "(needs CAP_SYS_NICE or an RLIMIT_RTPRIO >= the priority)")
    try:
        libc = _libc()
        if libc.mlockall(MCL_CURRENT | MCL_FUTURE | MCL_ONFAULT) != 0:
            err = ctypes.get_errno()
            warnings.append(f"mlockall failed ({os.strerror(err)}); memory may be paged out "
                            "(needs CAP_IPC_LOCK or a large RLIMIT_MEMLOCK)")
    except (OSError, AttributeError) as exc:
        warnings.append(f"mlockall unavailable ({exc})")
    if cpus:
        try:
            os.sched_setaffinity(0, cpus)
        except (OSError, ValueError) as exc:
            warnings.append(f"CPU affinity {sorted(cpus)} refused ({exc})")
    return warnings
