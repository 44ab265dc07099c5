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
                                          (["--prewarm-ms", "-1"], "--prewarm-ms must be between 0 and half"),
                                          (["--sched-fifo", "5", "--cpus", "x"], "--cpus: not a comma-separated")])
def test_bad_real_time_options_are_one_error_line(args, message):
    r = subprocess.run([sys.executable, "-m", "ecu", *args], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and r.stderr.startswith(f"error: {message}") and "Traceback" not in r.stderr


def _ticked(path, prewarm: bool):
    """An EcuService on a replay of the plant log, ticking every 20 ms of its clock, with
    EcuService._prewarm before every tick or not: (every frame it sent, its events, the ESKF's
    state, the decoder's counts)."""
    import can
    from ecu.pipeline import EcuPipeline
    from ecu.service import EcuService
    from tools.rig.replay_bus import ReplayBus
    bus, events = ReplayBus(), []
    service = EcuService(bus, EcuPipeline(), emit=events.append)
    with can.LogReader(str(path)) as reader:
        msgs = list(reader)
    k, now = 0, msgs[0].timestamp
    while k < len(msgs):
        while k < len(msgs) and msgs[k].timestamp <= now + 1e-9:
            bus.append(msgs[k])
            k += 1
        if prewarm:
            service._prewarm()
        service.tick(now)
        now += 0.02
    sent = [(m.arbitration_id, bytes(m.data)) for m in bus.sent]
    events = [{k: v for k, v in e.items() if k != "analysis_ms"} for e in events]     # (its run time)
    eskf = service.pipeline.eskf
    return sent, events, (eskf.x.tolist(), eskf.P.tolist(), eskf.anchors), dict(service.decoder.counts)


@pytest.fixture(scope="module")
def two_start_log(tmp_path_factory):
    log = tmp_path_factory.mktemp("realtime") / "plant.log"
    subprocess.run([sys.executable, "-m", "plant", "--log", str(log), "--starts", "2", "--idle", "0.3",
                    "--initial-rest", "0.2", "--speed-noise-rpm", "0.5"], cwd=ROOT, check=True,
                   capture_output=True, timeout=120)
    return log


def test_the_prewarm_changes_nothing_the_ecu_sends_or_learns(two_start_log):
    """run()'s prewarm before each tick runs the tick's work on scratch copies: the frames sent
    (payloads with their alive counters and CRCs), the events and the estimate are the same."""
    plain, warmed = _ticked(two_start_log, False), _ticked(two_start_log, True)
    assert sum(e["event"] == "report" for e in plain[1]) == 2
    assert len(plain[0]) > 100
    assert warmed == plain


def _run_live(path, idle_rx: bool, speed: float = 5.0):
    """EcuService.run() on a python-can virtual bus, on the real clock, while a thread sends the
    plant log's frames onto it with their recorded timestamps at `speed` x real time: (the start
    reports, the ESKF's state, the decoder's counts, the run's summary)."""
    import threading

    import can
    from ecu.pipeline import EcuPipeline
    from ecu.service import EcuService
    with can.LogReader(str(path)) as reader:
        msgs = list(reader)
    channel = f"idle-rx-{idle_rx}-{time.monotonic_ns()}"
    rx = can.Bus(interface="virtual", channel=channel)
    tx = can.Bus(interface="virtual", channel=channel, preserve_timestamps=True)
    events = []
    service = EcuService(rx, EcuPipeline(), emit=events.append)

    def send():
        t0, w0 = msgs[0].timestamp, time.monotonic()
        for m in msgs:
            time.sleep(max(0.0, (m.timestamp - t0) / speed - (time.monotonic() - w0)))
            tx.send(m)
        time.sleep(0.3)
        service.stop_requested = True

    sender = threading.Thread(target=send, daemon=True)
    sender.start()
    try:
        service.run(quiet_gc=False, idle_rx=idle_rx)
    finally:
        sender.join(5)
        tx.shutdown()
        rx.shutdown()
    reports = [{k: v for k, v in e.items() if k != "analysis_ms"} for e in events if e["event"] == "report"]
    eskf = service.pipeline.eskf
    return reports, (eskf.x.tolist(), eskf.P.tolist()), dict(service.decoder.counts), service.summary()


def test_frames_taken_in_between_ticks_give_what_the_ticks_gave(two_start_log):
    """run() takes in each frame as it arrives between ticks (idle_rx); the estimator runs on the
    frames' own time base, so the start reports and the final estimate are those of a run whose
    ticks receive every frame themselves, and every frame is read.  Real clock, real threads, a
    python-can virtual bus."""
    between, ticked = _run_live(two_start_log, True), _run_live(two_start_log, False)
    assert len(between[0]) == 2 and between[0] == ticked[0]
    assert between[1] == ticked[1] and between[2] == ticked[2]
    assert between[2]["read"] > 1000 and between[3]["recv_errors"] == ticked[3]["recv_errors"] == 0
    # most frames came in between ticks (a few arrive while a tick runs), none when it is off
    assert between[3]["idle_rx_frames"] > 0.8 * between[2]["read"] and ticked[3]["idle_rx_frames"] == 0
    assert between[3]["idle_rx_cpu_ms_p50"] is not None and ticked[3]["idle_rx_cpu_ms_p50"] is None


def test_the_ecu_cli_mirrors_the_real_time_defaults():
    import ecu.__main__ as cli
    import ecu.realtime
    import ecu.service
    assert (cli.SPIN_S, cli.PREWARM_S) == (ecu.realtime.SPIN_S, ecu.service.PREWARM_S)


def test_prewarms_that_delay_their_ticks_are_stopped():
    """On a machine too slow for the prewarm (the vcan VM's emulated CPU), run() stops it once
    three have run past their tick (over 1 % of those run), and says so in its summary."""
    from ecu.pipeline import EcuPipeline
    from ecu.service import EcuService
    from tools.rig.replay_bus import ReplayBus
    service = EcuService(ReplayBus(), EcuPipeline(), emit=lambda e: None)
    now = [0.0]

    def sleep(s):
        now[0] += max(0.0, s)

    def slow_prewarm():
        now[0] += 0.003                     # 3 ms, woken 1.5 ms before the tick: 1.5 ms late

    service._prewarm = slow_prewarm
    tick = service.tick

    def counted(t, send_at=None):
        tick(t, send_at)
        service.stop_requested = service.ticks >= 50

    service.tick = counted
    service.run(clock=lambda: now[0], sleep=sleep, cpu_clock=lambda: now[0], spin_s=0.0, quiet_gc=False)
    s = service.summary()
    assert service.ticks == 50 and (s["prewarms"], s["prewarms_late"]) == (3, 3)
    assert s["prewarm_stopped_ms"] == pytest.approx(1.5) and service.prewarm_s == 0.0


def test_a_failed_receive_between_ticks_is_counted_and_the_wait_goes_on_asleep():
    """run()'s reception between ticks: a receive that raises (a udp_multicast datagram that is
    not a CAN frame) is counted as malformed, the rest of the wait is a sleep (no busy loop on
    a failing socket), and the frames behind it are taken by the tick's drain."""
    import can
    from ecu.pipeline import EcuPipeline
    from ecu.service import EcuService
    from tools.rig.replay_bus import ReplayBus

    class Junk(ReplayBus):
        calls = 0

        def recv(self, timeout=None):
            Junk.calls += 1
            if Junk.calls == 1:
                raise can.CanOperationError("could not unpack received message")
            return super().recv(timeout)

    bus = Junk()
    svc = EcuService(bus, EcuPipeline(), emit=lambda e: None)
    svc.idle_rx = True
    now, slept = [0.0], []

    def sleep(s):
        slept.append(s)
        now[0] += s

    bus.append(can.Message(timestamp=0.0, arbitration_id=0x7FF, data=bytes(8), is_extended_id=False))
    svc._idle(0.015, lambda: now[0], sleep, lambda: 0.0)
    assert Junk.calls == 1 and svc.recv_errors == 1 and svc.decoder.rejected["malformed"] == 1
    assert slept == [pytest.approx(0.015)] and svc.idle_rx_frames == 0
    svc.tick(now[0])                        # the frame behind it: the tick's drain
    assert svc.decoder.rejected["unknown_id"] == 1


def test_the_reception_between_ticks_stops_at_its_cpu_budget():
    """A flood between ticks: the reception stops once it used DRAIN_BUDGET of the period's
    CPU (checked every 16 frames), counts that, and sleeps the rest of the wait; the frames
    still coming wait in the socket."""
    import can
    from ecu.pipeline import EcuPipeline
    from ecu.service import DRAIN_BUDGET, EcuService

    class Endless:
        def recv(self, timeout=None):
            return can.Message(timestamp=0.0, arbitration_id=0x7FF, data=bytes(8), is_extended_id=False)

        def send(self, msg, timeout=None):
            pass

    svc = EcuService(Endless(), EcuPipeline(), emit=lambda e: None)
    svc.idle_rx = True
    cpu, slept = [0.0], []

    def cpu_clock():
        cpu[0] += 0.3 * DRAIN_BUDGET * svc.tick_s       # each reading: 30 % of the budget later
        return cpu[0]

    svc._idle(1.0, lambda: 0.0, slept.append, cpu_clock)
    assert (svc.idle_rx_frames, svc.idle_rx_stopped) == (64, 1) and slept == [1.0]
    assert svc.decoder.rejected["unknown_id"] == 64
