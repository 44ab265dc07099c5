"""`python -m plant` as a process: --describe, log files, errors, and a real udp_multicast bus."""
import argparse
import json
import os
import random
import signal
import socket
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import can
import numpy as np
import pytest

import dbc
from dbc import bus as dbc_bus, e2e
from plant import can_front
from plant.params import PlantParams
from plant.simulate import simulate

ROOT = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "PYTHONPATH": str(ROOT)}
SHORT = ["--starts", "1", "--idle", "0.2", "--initial-rest", "0.1"]
IDS = [0x100, 0x101, 0x1F0]   # EngineData, IsgData, PlantTruth: the order within a cycle
MULTICAST_OK = os.environ.get("IN_PRIVATE_NETNS") == "1" or os.environ.get("CAN_ALLOW_MULTICAST") == "1"
needs_multicast = pytest.mark.skipif(not MULTICAST_OK, reason=(
    "opens a udp_multicast bus: run inside /work/shared/tools/in-private-netns "
    "(IN_PRIVATE_NETNS=1) or set CAN_ALLOW_MULTICAST=1"))


def plant(*args, timeout=60):
    return subprocess.run([sys.executable, "-m", "plant", *args], cwd=ROOT, env=ENV,
                          capture_output=True, text=True, timeout=timeout)


def events(stdout):
    return [json.loads(line) for line in stdout.splitlines()]


def numbers(obj):
    if isinstance(obj, dict):
        return [n for v in obj.values() for n in numbers(v)]
    if isinstance(obj, list):
        return [n for v in obj for n in numbers(v)]
    return [obj]


def test_describe_schema_and_values():
    # a bus that cannot be opened proves --describe never touches one
    r = plant("--describe", "-i", "socketcan", "-c", "no_such_can9")
    assert r.returncode == 0 and r.stderr == ""
    d = json.loads(r.stdout)
    assert {"natural_frequencies_hz", "critical_speed_rpm", "drivetrain_mode", "reduced",
            "params"} <= set(d)
    assert d["natural_frequencies_hz"]["stage1"][1] == pytest.approx(13.64, abs=0.01)
    assert d["natural_frequencies_hz"]["stage2"][1] == pytest.approx(14.53, abs=0.01)
    assert d["critical_speed_rpm"] == pytest.approx(435.9, abs=1.0)
    assert set(d["reduced"]) == {"keq", "gear_ratio", "inertia_isg", "inertia_ice"}
    assert {"natural_frequency_hz", "damping_ratio"} <= set(d["drivetrain_mode"])
    assert d["params"] == PlantParams().to_dict()
    assert all(type(n) is float for n in numbers(d))


def test_describe_uses_params_file(tmp_path):
    path = tmp_path / "p.json"
    path.write_text(json.dumps({"drivetrain": {"K23_stage1": 1600.0}}))
    d = json.loads(plant("--describe", "--params", str(path)).stdout)
    stages = d["natural_frequencies_hz"]
    assert stages["stage1"][1] == pytest.approx(stages["stage2"][1])
    assert d["params"]["drivetrain"]["K23_stage1"] == 1600.0


# --- log files -----------------------------------------------------------------------------

def quantised(value, signal):
    value = min(max(value, signal.minimum), signal.maximum)
    return round(value / signal.scale) * signal.scale + signal.offset


def expected_signals(s):
    """Independent statement of the frame contents of one Sample (not via FrameEncoder)."""
    return [{"EngineSpeed": s.engine_speed_rpm, "FuelInjection": float(s.fuel_injection)},
            {"IsgSpeed": s.isg_speed_rpm, "IsgTorque": s.isg_torque_nm},
            {"DamperTorqueTrue": s.damper_torque_true, "EngineTorqueTrue": s.engine_torque_true,
             "StartId": float(s.start_id % 65536), "DamperTwistTrue": s.damper_twist_true}]


def check_frames(frames, samples):
    """Round trip, order, E2E CRC and alive counters of a plant frame sequence."""
    db = dbc.load()
    assert [f.arbitration_id for f in frames] == IDS * len(samples)
    for k, sample in enumerate(samples):
        for msg, want in zip(frames[3 * k:3 * k + 3], expected_signals(sample)):
            assert not msg.is_extended_id and msg.dlc == 8
            message = db.get_message_by_frame_id(msg.arbitration_id)
            got = db.decode_message(msg.arbitration_id, msg.data, decode_choices=False)
            for name, value in want.items():
                assert got[name] == pytest.approx(quantised(value, message.get_signal_by_name(name)),
                                                  abs=1e-9), (k, name)
    for fid in dbc.E2E_MESSAGES:
        fid = db.get_message_by_name(fid).frame_id
        mine = [f for f in frames if f.arbitration_id == fid]
        assert all(e2e.check_crc(fid, f.data) for f in mine)
        assert [f.data[1] & 0x0F for f in mine] == [k % 15 for k in range(len(mine))]


@pytest.mark.parametrize("suffix", [".log", ".asc"])
def test_log_file_round_trip(tmp_path, suffix):
    path = tmp_path / f"out{suffix}"
    r = plant(*SHORT, "--log", str(path))
    assert r.returncode == 0 and r.stderr == ""
    ev = events(r.stdout)
    assert ev[0] == {"event": "ready", "interface": "log", "channel": str(path), "cycle_ms": 10.0}
    assert [e["event"] for e in ev[1:]] == ["start_begun", "start_ended", "done"]
    samples = list(simulate(PlantParams(), starts=1, idle_s=0.2, cycle_s=0.01, initial_rest_s=0.1))
    assert ev[-1] == {"event": "done", "frames": 3 * len(samples), "late_cycles": 0, "clamped": 0}
    assert ev[1]["t"] == pytest.approx(0.11) and ev[2]["t"] > ev[1]["t"]

    frames = list(can.LogReader(str(path)))
    check_frames(frames, samples)
    ts = np.array([f.timestamp for f in frames]).reshape(-1, 3)
    want = np.array([s.t for s in samples])
    if suffix == ".asc":     # ASC stores times relative to the first frame
        want -= want[0]
    np.testing.assert_allclose(ts, np.repeat(want[:, None], 3, axis=1), atol=2e-6)
    np.testing.assert_allclose(np.diff(ts[:, 0]), 0.01, atol=2e-6)


def test_encoder_clamps_and_counts():
    sample = next(iter(simulate(PlantParams(), starts=1, cycle_s=0.01)))
    enc = can_front.FrameEncoder()
    frames = enc.encode(replace(sample, engine_speed_rpm=1e5, damper_twist_true=-9.0))
    got = dbc.load().decode_message(0x100, frames[0].data)
    assert enc.clamped == 2 and got["EngineSpeed"] == 8191.875


def test_sender_skips_ahead_when_late():
    class SlowBus:       # third cycle's send stalls for 3.5 cycles
        sent = []

        def send(self, msg):
            self.sent.append(time.monotonic())
            if len(self.sent) == 7:
                time.sleep(0.035)
    samples = list(simulate(PlantParams(), starts=1, cycle_s=0.01))[:10]
    stats = can_front.send_realtime(SlowBus(), samples, can_front.FrameEncoder(), 0.01)
    # behind by 2.5 cycles at the 4th deadline: 2 slots skipped (3 if the host stalls > 5 ms)
    assert stats.frames == 30 and stats.late_cycles in (2, 3)


# --- bad input -----------------------------------------------------------------------------

def assert_usage_error(r, needle):
    lines = r.stderr.splitlines()
    assert r.returncode == 2 and r.stdout == ""
    assert len(lines) == 1 and lines[0].startswith("error: ") and needle in lines[0], r.stderr


@pytest.mark.parametrize("text,needle", [("{oops", "not valid JSON"),
                                         ('{"drivetrain": {"J9": 1}}', "J9")])
def test_bad_params_file(tmp_path, text, needle):
    path = tmp_path / "bad.json"
    path.write_text(text)
    r = plant("--params", str(path), "--log", str(tmp_path / "x.log"))
    assert_usage_error(r, needle)
    assert str(path) in r.stderr and not (tmp_path / "x.log").exists()


@pytest.mark.parametrize("cycle", ["0.5", "25", "2.25", "ten"])
def test_bad_cycle(tmp_path, cycle):
    assert_usage_error(plant("--cycle-ms", cycle, "--log", str(tmp_path / "x.log")), "cycle-ms")


def test_unopenable_bus_and_log():
    assert_usage_error(plant("-i", "socketcan", "-c", "no_such_can9"), "cannot open the CAN bus")
    assert_usage_error(plant("--log", "/nonexistent/dir/x.log"), "cannot open log")


def test_log_format_without_its_package_is_one_error_line(tmp_path):
    """python-can's MF4 writer needs asammdf (the [mf4] extra): without it one error line, exit 2;
    asammdf's import is blocked in the child, so this runs whether or not it is installed."""
    pytest.importorskip("can.io.mf4")
    code = ("import sys; sys.modules['asammdf'] = None; from plant.__main__ import main; "
            f"sys.exit(main(['--log', {str(tmp_path / 'x.mf4')!r}, '--starts', '1']))")
    r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=ENV, capture_output=True, text=True, timeout=60)
    assert_usage_error(r, "cannot write")


# --- a real udp_multicast bus (private network namespace only) -----------------------------

def unique_group():
    return "ff15:7079:7468:6f6e:6465:6d6f:%04x:%04x" % (os.getpid() & 0xFFFF,
                                                        random.getrandbits(16))


def listener(group):
    parser = argparse.ArgumentParser()
    dbc_bus.add_bus_arguments(parser)
    bus = dbc_bus.open_bus(parser.parse_args(["-i", "udp_multicast", "-c", group]))
    try:   # only this group's datagrams (Linux delivers all joined groups on the port otherwise)
        sock = bus._multicast._socket
        sock.setsockopt(socket.IPPROTO_IPV6, getattr(socket, "IPV6_MULTICAST_ALL", 29), 0)
    except (AttributeError, OSError):
        pass
    return bus


def start_plant(group, *args):
    return subprocess.Popen([sys.executable, "-m", "plant", *args, "-i", "udp_multicast",
                             "-c", group], cwd=ROOT, env=ENV, text=True,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)


@needs_multicast
def test_real_bus_cycle_time_and_e2e():
    group = unique_group()
    rx = listener(group)
    clocks = (time.time(), time.monotonic())
    try:
        proc = start_plant(group, *SHORT)
        frames, deadline = [], time.monotonic() + 30
        while time.monotonic() < deadline:
            msg = rx.recv(0.2)
            if msg is not None:
                frames.append(msg)
            elif proc.poll() is not None:
                break
        out, err = proc.communicate(timeout=10)
    finally:
        rx.shutdown()
    # the receive timestamps are wall-clock time, the plant's deadlines monotonic: where the wall
    # clock is being slewed (seen here: +0.5 %, 12 ms over the run) one plant cycle is
    # 10 ms × this rate on the timestamps
    wall_rate = (time.time() - clocks[0]) / (time.monotonic() - clocks[1])
    assert proc.returncode == 0 and err == ""
    ev = events(out)
    assert ev[0] == {"event": "ready", "interface": "udp_multicast", "channel": group,
                     "cycle_ms": 10.0}
    done = ev[-1]
    samples = list(simulate(PlantParams(), starts=1, idle_s=0.2, cycle_s=0.01, initial_rest_s=0.1))
    assert done["frames"] == len(frames) == 3 * len(samples)
    check_frames(frames, samples)
    # Periods from the kernel receive timestamps.  Measured here (idle machine, 3 runs):
    # median 9.995..10.003 ms, p1..p99 9.54..10.38 ms, extremes 5.7..14.2 ms (one scheduler
    # hiccup, caught up by the absolute deadlines); under a loaded CI machine p99 reached 12 ms.
    # Bounds: median ±0.5 ms, p90 of |error| ≤ 5 ms (tail latency is the benchmark's business:
    # tools.bench), and the whole run spans (n − 1 + late_cycles) cycles ±5 ms (no drift).
    for fid in IDS:
        ts = np.array([f.timestamp for f in frames if f.arbitration_id == fid])
        err_ms = np.diff(ts) * 1e3 - 10.0
        span_ms = (ts[-1] - ts[0]) * 1e3 - 10.0 * wall_rate * (len(ts) - 1 + done["late_cycles"])
        summary = (f"0x{fid:X}: median {np.median(err_ms):+.3f} ms, "
                   f"p90 |err| {np.percentile(np.abs(err_ms), 90):.3f} ms, span {span_ms:+.3f} ms "
                   f"(wall clock at {wall_rate - 1:+.2%} of monotonic)")
        assert abs(np.median(err_ms)) < 0.5, summary
        assert np.percentile(np.abs(err_ms), 90) < 5.0, summary
        assert abs(span_ms) < 5.0, summary


@needs_multicast
@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGINT])
def test_signal_mid_run_exits_cleanly(signum):
    group = unique_group()
    proc = start_plant(group, "--starts", "3")
    try:
        ready = json.loads(proc.stdout.readline())
        assert ready["event"] == "ready"
        time.sleep(0.5)
        proc.send_signal(signum)
        out, err = proc.communicate(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0 and err == ""
    done = events(out)[-1]
    assert done["event"] == "done" and 0 < done["frames"] < 3 * 1000 and done["frames"] % 3 == 0


def test_the_readme_canplayer_line_names_the_logs_channel(tmp_path):
    """canplayer -I FILE DEST=SRC replays only the frames whose channel in the log is SRC: the
    README's SRC must be what the plant writes (issue 16: `vcan0=can0` sent 0 frames)."""
    import re
    readme = (ROOT / "README.md").read_text(encoding="utf-8")
    m = re.search(r"canplayer -I plant\.log (\S+)=([^\s`]+)", readme)
    assert m, "the README has no canplayer line"
    log = tmp_path / "plant.log"
    r = plant("--log", str(log), "--starts", "1", "--idle", "0.2")
    assert r.returncode == 0, r.stderr
    channels = {line.split()[1] for line in log.read_text().splitlines()}
    assert channels == {m.group(2)}, (m.group(0), channels)
