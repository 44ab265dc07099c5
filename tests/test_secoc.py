"""SecOC-style authentication on CAN FD (dbc.secoc, issue 17 point 2): forged, replayed and
wrongly keyed frames are rejected with their reasons, in-process (the sender and receiver
objects, the ECU's InputDecoder on python-can's virtual bus) and with the real plant and ECU as
processes (--fd --auth); the key file's rules; the secured DBC variant agrees with the contract;
the CLI errors (no --fd, no cryptography package)."""
from __future__ import annotations

import itertools
import os
import subprocess
import sys
import time

import can
import cantools
import pytest

import dbc
from dbc import secoc
from ecu.frames import InputDecoder

pytest.importorskip("cryptography")

from test_extras import BLOCK, assert_one_error_line  # noqa: E402

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
ENG, ISG = 0x100, 0x101
KEY = bytes(range(16))
OTHER_KEY = bytes(range(1, 17))


def key_file(tmp_path, content: bytes | str = KEY.hex() + "\n", name="k.key", mode=0o600):
    p = tmp_path / name
    p.write_bytes(content.encode() if isinstance(content, str) else content)
    p.chmod(mode)
    return p


def pdu(k: int) -> bytes:
    return bytes([k & 0xFF] * 8)


# ---- the profile: sender and receiver objects -----------------------------------------------

def test_authentic_frames_pass_and_a_forged_one_is_rejected():
    signer, verifier = secoc.Signer(KEY), secoc.Verifier(KEY)
    frames = [signer.secure(ENG, pdu(k)) for k in range(4)]
    assert all(len(f) == secoc.FRAME_BYTES == 20 for f in frames)
    assert verifier.verify(ENG, frames[0]) == (pdu(0), None)
    for byte in (0, 7, 8, 11, 12, 19):          # the PDU, the freshness value, the MAC
        forged = bytearray(frames[1])
        forged[byte] ^= 0x01
        assert verifier.verify(ENG, bytes(forged)) == (None, "auth_mac"), byte
    assert verifier.verify(ISG, frames[1]) == (None, "auth_mac")      # another Data ID
    assert verifier.verify(ENG, frames[1]) == (pdu(1), None)          # the rejections moved nothing
    assert verifier.verify(ENG, frames[1][:8], is_fd=False) == (None, "auth_format")
    assert verifier.verify(ENG, frames[2], is_fd=False) == (None, "auth_format")


def test_a_replayed_frame_is_rejected_as_replayed():
    signer, verifier = secoc.Signer(KEY), secoc.Verifier(KEY)
    frames = [signer.secure(ENG, pdu(k)) for k in range(5)]
    for f in frames[:3]:
        assert verifier.verify(ENG, f)[1] is None
    assert verifier.verify(ENG, frames[2]) == (None, "auth_replayed")      # the last one again
    assert verifier.verify(ENG, frames[0]) == (None, "auth_replayed")      # an older one
    assert verifier.verify(ENG, frames[4]) == (pdu(4), None)               # one lost: within the window
    assert verifier.verify(ENG, frames[3]) == (None, "auth_replayed")      # late: behind the last accepted


def test_a_wrong_key_rejects_every_frame():
    signer, verifier = secoc.Signer(KEY), secoc.Verifier(OTHER_KEY)
    reasons = {verifier.verify(fid, signer.secure(fid, pdu(k)))[1] for k in range(50) for fid in (ENG, ISG)}
    assert reasons == {"auth_mac"} and verifier.last == {}


def test_a_jump_beyond_the_window_is_followed_only_when_continued():
    """A restarted sender (its counter far ahead) is rejected once, then followed; the old
    session's frames are then replays."""
    clock = [1000.0]
    signer = secoc.Signer(KEY, clock=lambda: clock[0])
    verifier = secoc.Verifier(KEY, window=10, clock=lambda: clock[0])
    old = [signer.secure(ENG, pdu(k)) for k in range(3)]
    assert all(verifier.verify(ENG, f)[1] is None for f in old)
    clock[0] += 60.0                                    # the sender restarts a minute later
    restarted = secoc.Signer(KEY, clock=lambda: clock[0])
    new = [restarted.secure(ENG, pdu(k)) for k in range(3)]
    assert verifier.verify(ENG, new[0]) == (None, "auth_freshness_window")
    assert verifier.verify(ENG, new[1]) == (pdu(1), None) and verifier.resyncs == 1
    assert verifier.verify(ENG, new[2]) == (pdu(2), None)
    assert verifier.verify(ENG, old[2]) == (None, "auth_replayed")


def test_the_freshness_counter_carries_over_its_32_bits():
    """The frame holds the low 32 bits; the receiver rebuilds the 64-bit value across a wrap."""
    clock = [(1 << 32) - 2 + 2 ** 40]                 # ms: two frames before the low bits wrap
    signer = secoc.Signer(KEY, clock=lambda: clock[0] / 1000.0)
    verifier = secoc.Verifier(KEY, clock=lambda: clock[0] / 1000.0)
    frames = [signer.secure(ENG, pdu(k)) for k in range(5)]
    assert [verifier.verify(ENG, f)[1] for f in frames] == [None] * 5
    assert verifier.last[ENG] == signer.freshness[ENG] and verifier.last[ENG] & 0xFFFFFFFF == 2


# ---- the ECU's decoder, frames from the plant's encoder on python-can's virtual bus -----------

def test_the_ecu_decoder_on_a_virtual_bus_takes_authentic_frames_and_counts_the_rest():
    from plant.can_front import FrameEncoder
    from plant.params import PlantParams
    from plant.simulate import simulate

    encoder = FrameEncoder(dbc.load(), signer=secoc.Signer(KEY))
    good, wrong_key = InputDecoder(verifier=secoc.Verifier(KEY)), InputDecoder(verifier=secoc.Verifier(OTHER_KEY))
    plain = InputDecoder()
    channel = f"secoc-{os.getpid()}"
    tx, rx = can.Bus(interface="virtual", channel=channel), can.Bus(interface="virtual", channel=channel)
    try:
        sent, stamps = [], []       # the simulated times (the virtual bus stamps its wall clock)
        for sample in itertools.islice(simulate(PlantParams(), starts=1, idle_s=0.3), 60):
            for msg in encoder.encode(sample):
                stamps.append(msg.timestamp)
                tx.send(msg)
                sent.append(msg)
        stamps += [stamps[-1] + 0.001] * 2
        replayed = [m for m in sent if m.arbitration_id == ENG][10]
        forged = can.Message(arbitration_id=ENG, is_extended_id=False, is_fd=True, timestamp=replayed.timestamp,
                             data=bytes([replayed.data[0] ^ 0x40]) + bytes(replayed.data[1:]))
        tx.send(replayed)
        tx.send(forged)
        received = []
        while (m := rx.recv(timeout=0.2)) is not None:
            received.append(m)
    finally:
        tx.shutdown()
        rx.shutdown()
    assert len(received) == len(sent) + 2
    assert all(m.is_fd and len(m.data) == 20 for m in received if m.arbitration_id in (ENG, ISG))
    for decoder in (good, wrong_key, plain):
        for m, t in zip(received, stamps):
            m.timestamp = t
            decoder.accept(m, t)
    inputs = sum(m.arbitration_id in (ENG, ISG) for m in sent)
    assert good.counts["accepted"] == inputs and dict(good.rejected) == {"auth_replayed": 1, "auth_mac": 1}
    assert len(good.pop_samples()) > 40
    assert good.counts["accepted"] == inputs
    assert wrong_key.counts["accepted"] == 0 and dict(wrong_key.rejected) == {"auth_mac": inputs + 2}
    assert plain.counts["accepted"] == 0 and dict(plain.rejected) == {"fd_frame": inputs + 2}


def test_e2e_error_flag_is_set_by_auth_rejections():
    from ecu.service import EcuService
    from ecu.pipeline import EcuPipeline

    bus = can.Bus(interface="virtual", channel=f"secoc-flag-{os.getpid()}")
    try:
        service = EcuService(bus, EcuPipeline(), verifier=secoc.Verifier(KEY), emit=lambda e: None)
        assert not service.fault_flags() & dbc.FaultFlag.E2E_ERROR
        service.decoder.rejected["auth_mac"] += 1
        assert service.fault_flags() & dbc.FaultFlag.E2E_ERROR
        assert "auth_resyncs" in service.decoder.summary()
    finally:
        bus.shutdown()


# ---- the key file -----------------------------------------------------------------------------

def test_key_files_raw_or_hex_and_what_is_refused(tmp_path):
    assert secoc.load_key(key_file(tmp_path, KEY, "raw.key")) == KEY
    assert secoc.load_key(key_file(tmp_path, "  " + KEY.hex().upper() + "\n", "hex.key")) == KEY
    with pytest.raises(secoc.AuthError, match=r"short.key: 15 bytes; an AES-128 key is 16 raw bytes or 32 hex"):
        secoc.load_key(key_file(tmp_path, KEY[:15], "short.key"))
    with pytest.raises(secoc.AuthError, match="not hex digits"):
        secoc.load_key(key_file(tmp_path, "z" * 32, "z.key"))
    with pytest.raises(secoc.AuthError, match=r"open.key: mode 0644: group or others may read it"):
        secoc.load_key(key_file(tmp_path, KEY, "open.key", mode=0o644))
    with pytest.raises(secoc.AuthError, match="larger than 256 bytes"):
        secoc.load_key(key_file(tmp_path, b"0" * 1000, "big.key"))
    with pytest.raises(secoc.AuthError, match="No such file"):
        secoc.load_key(tmp_path / "missing.key")
    fifo = tmp_path / "fifo.key"
    os.mkfifo(fifo, 0o600)
    with pytest.raises(secoc.AuthError, match="a FIFO, not a regular file"):
        secoc.load_key(fifo)


# ---- the secured DBC variant ----------------------------------------------------------------

def _layout(message):
    return [(s.name, s.start, s.length, s.byte_order, s.is_signed, s.scale, s.offset, s.minimum, s.maximum)
            for s in message.signals]


def test_the_secured_dbc_is_the_contract_with_the_secoc_trailer():
    base, sec = dbc.load(), dbc.load(secoc.SECOC_DBC_PATH)
    assert [m.name for m in base.messages] == [m.name for m in sec.messages]
    for m in base.messages:
        s = sec.get_message_by_name(m.name)
        assert (s.frame_id, s.cycle_time, s.senders) == (m.frame_id, m.cycle_time, m.senders)
        if m.name in dbc.E2E_MESSAGES:
            assert (s.length, s.is_fd) == (secoc.FRAME_BYTES, True)
            assert _layout(s)[:len(m.signals)] == _layout(m)
            assert [x[:4] for x in _layout(s)[len(m.signals):]] == [
                ("SecOcFreshness", 71, 32, "big_endian"), ("SecOcMac", 103, 64, "big_endian")]
        else:
            assert (s.length, s.is_fd, _layout(s)) == (m.length, False, _layout(m))
    # a frame the plant sends decodes with cantools as the payload, the freshness and the MAC
    signer = secoc.Signer(KEY)
    payload = base.get_message_by_name(dbc.ISG_DATA).encode(
        {"Crc": 0, "AliveCounter": 3, "IsgSpeed": 812.5, "IsgTorque": -40.0})
    frame = signer.secure(ISG, payload)
    values = sec.decode_message(ISG, frame, decode_choices=False)
    assert values == {**base.decode_message(ISG, payload, decode_choices=False),
                      "SecOcFreshness": signer.freshness[ISG] & 0xFFFFFFFF,
                      "SecOcMac": int.from_bytes(frame[12:], "big")}


# ---- the command lines --------------------------------------------------------------------

def _run(module, *args, without=()):
    env = {**os.environ, "PYTHONPATH": ROOT}
    cmd = ([sys.executable, "-c", BLOCK, module, ",".join(without), *map(str, args)] if without
           else [sys.executable, "-m", module, *map(str, args)])
    return subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=120)


@pytest.mark.parametrize("module,bus", [("ecu", ["-i", "virtual", "-c", "secoc-cli"]),
                                        ("plant", ["--log", "never-written.log"])])
def test_auth_needs_fd_a_good_key_and_the_cryptography_package(module, bus, tmp_path):
    key = key_file(tmp_path)
    bus = [str(tmp_path / b) if b.endswith(".log") else b for b in bus]
    assert_one_error_line(_run(module, *bus, "--auth", key), "--auth needs --fd")
    assert_one_error_line(_run(module, *bus, "--fd", "--auth", key_file(tmp_path, KEY[:8], "short.key")),
                          "short.key: 8 bytes")
    assert_one_error_line(_run(module, *bus, "--fd", "--auth", key, without=("cryptography",)),
                          "--auth needs the 'cryptography' package")
    assert not (tmp_path / "never-written.log").exists()


# ---- the real plant and ECU over udp_multicast ---------------------------------------------

def test_plant_and_ecu_with_fd_auth_report_their_starts_and_a_wrong_key_rejects_all(live, tmp_path):
    key, wrong = key_file(tmp_path), key_file(tmp_path, OTHER_KEY.hex(), "wrong.key")
    ecu = live.ecu("--fd", "--auth", key)
    ecu_wrong = live.ecu("--fd", "--auth", wrong)
    assert ecu.wait_for("ready", 1)["auth"] == secoc.PROFILE
    plant = live.plant("--fd", "--auth", key, "--starts", "2", "--idle", "0.3")
    assert plant.wait_for("ready", 30)["auth"] == secoc.PROFILE
    done = plant.wait_for("done", 60)
    deadline = time.monotonic() + 10
    while len([e for e in ecu.events if e.get("event") in ("report", "start_aborted")]) < 2 \
            and time.monotonic() < deadline:
        time.sleep(0.05)
    reports = ecu.of_kind("report")
    ecu.stop()
    ecu_wrong.stop()
    stopped, stopped_wrong = ecu.wait_for("stopped", 5), ecu_wrong.wait_for("stopped", 5)
    print(f"\nright key: {stopped['frames']}\nwrong key: {stopped_wrong['frames']}")
    assert [r["start_id"] for r in reports] == [1, 2], ecu.events[-6:]
    assert stopped["frames"]["accepted"] >= 0.95 * 2 * done["frames"] / 3
    assert not any(r.startswith("auth_") for r in stopped["frames"]["rejected"])
    frames = stopped_wrong["frames"]
    assert frames["accepted"] == 0 and not ecu_wrong.of_kind("report")
    assert set(frames["rejected"]) == {"auth_mac"} and frames["rejected"]["auth_mac"] >= 0.95 * 2 * done["frames"] / 3
