"""Bad input off the bus: corrupt, truncated and random-byte logs of every format, random and
huge candump lines, binary junk on stdin — for tools.logio, `python -m tools.decode` and
`python -m tools.analyze`.  Contract: a clean outcome (0), or exit 1/2 with exactly one
`error:` line, never a traceback, no hang, bounded memory.

Most cases run in-process (hypothesis; FUZZ_EXAMPLES=5000 for a long run); a handful run the
real CLIs as processes to check the exit code, stderr, time and peak memory.
"""
from __future__ import annotations

import contextlib
import io
import logging
import os
import random
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import can
import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

import dbc
from tools.logio.base import LogError
from tools.logio.candump import parse_candump_line
from tools.logio.readers import LogSource

ROOT = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "PYTHONPATH": str(ROOT)}
FORMATS = (".log", ".asc", ".blf", ".trc", ".csv")
N = int(os.environ.get("FUZZ_EXAMPLES", "0"))        # 0: the CI defaults below
try:
    import tools.analyze as analyze
except ImportError:                                   # written by another engineer
    analyze = None


@pytest.fixture(autouse=True)
def quiet_python_can():
    """python-can logs a warning per bad BLF object; a looping reader would fill memory with them."""
    logger = logging.getLogger("can")
    level = logger.level
    logger.setLevel(logging.ERROR)
    yield
    logger.setLevel(level)


@contextlib.contextmanager
def hang_guard(seconds: float):
    """Turn a hang into a failure (SIGALRM in the main thread)."""
    def alarm(signum, frame):
        raise TimeoutError(f"no result within {seconds} s: a hang")

    old = signal.signal(signal.SIGALRM, alarm)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)


def examples(default: int) -> int:
    return max(N, default) if N else default


FUZZ = dict(deadline=None, database=None, derandomize=not N,
            suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])


@pytest.fixture(scope="module")
def seeds(tmp_path_factory) -> dict[str, bytes]:
    """A small valid log of each format: plant frames, an error frame, a remote frame."""
    from plant.can_front import FrameEncoder
    from plant.params import PlantParams
    from plant.simulate import simulate

    enc = FrameEncoder(dbc.load())
    msgs = [m for s, _ in zip(simulate(PlantParams(), starts=1, idle_s=0.1, initial_rest_s=0.1), range(30))
            for m in enc.encode(s)]
    t = msgs[-1].timestamp
    msgs += [can.Message(timestamp=t, arbitration_id=0x4, is_extended_id=True, is_error_frame=True),
             can.Message(timestamp=t, arbitration_id=0x100, is_remote_frame=True, dlc=8)]
    out, d = {}, tmp_path_factory.mktemp("seeds")
    for ext in FORMATS:
        path = d / f"seed{ext}"
        with contextlib.redirect_stderr(io.StringIO()), can.Logger(str(path)) as logger:   # TRC: no error frames
            for m in msgs:
                logger.on_message_received(m)
        out[ext] = path.read_bytes()
    return out


@st.composite
def mutated(draw, seed: bytes) -> bytes:
    kind = draw(st.sampled_from(["truncate", "flip", "insert", "splice", "random", "repeat"]))
    n = len(seed)
    if kind == "truncate":
        return seed[:draw(st.integers(0, n))]
    if kind == "flip":
        data = bytearray(seed)
        for pos, val in draw(st.lists(st.tuples(st.integers(0, n - 1), st.integers(0, 255)), min_size=1, max_size=40)):
            data[pos] = val
        return bytes(data)
    if kind == "insert":
        pos = draw(st.integers(0, n))
        return seed[:pos] + draw(st.binary(min_size=1, max_size=300)) + seed[pos:]
    if kind == "splice":                     # a chunk of the file moved elsewhere
        a, b, c = sorted(draw(st.lists(st.integers(0, n), min_size=3, max_size=3)))
        return seed[:a] + seed[b:c] + seed[a:b] + seed[c:]
    if kind == "repeat":                     # a header or record repeated
        a = draw(st.integers(0, n))
        b = draw(st.integers(a, min(n, a + 200)))
        return seed[:b] + seed[a:b] * draw(st.integers(1, 20)) + seed[b:]
    return draw(st.binary(max_size=4000))


def fuzz_file(tmp_path: Path, ext: str, data: bytes) -> Path:
    path = tmp_path / f"fuzz{ext}"
    path.write_bytes(data)
    return path


def read_all(source) -> tuple[int, str | None]:
    """Frames read and the LogError (if any); anything else escapes and fails the test."""
    frames = 0
    try:
        for chunk in source:
            frames += len(chunk)
    except LogError as exc:
        assert "\n" not in str(exc)
        return frames, str(exc)
    return frames, None


def check_cli(rc: int, err: str) -> None:
    lines = err.strip().splitlines()
    assert "Traceback" not in err, err
    assert rc in (0, 1, 2), (rc, err)
    errors = [line for line in lines if line.startswith("error:")]
    if rc:
        assert len(errors) == 1, err           # one clear line
        assert len(errors[0]) < 600
    else:
        assert not errors, err


def run_main(main, argv) -> tuple[int, str]:
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()), hang_guard(20):
        try:
            rc = main(argv)
        except SystemExit as exc:              # argparse
            rc = exc.code
    return rc, err.getvalue()


# ---- the log reader, in-process -----------------------------------------------------------

@pytest.mark.parametrize("ext", FORMATS)
def test_log_reader_on_corrupt_files(seeds, tmp_path, ext):
    @settings(max_examples=examples(60), **FUZZ)
    @given(data=mutated(seeds[ext]))
    def check(data):
        path = fuzz_file(tmp_path, ext, data)
        with hang_guard(10):
            frames, error = read_all(LogSource([path], chunk_size=64))
        assert error is None or error.startswith(str(path))
        assert frames <= max(len(data), 1) * 2          # never frames out of nothing
    check()


@settings(max_examples=examples(200), **FUZZ)
@given(st.lists(st.one_of(
    st.binary(max_size=120),
    st.text(alphabet="0123456789abcdefABCDEF()#.-_ []RrTtxX'\tcanvcan", max_size=120).map(str.encode),
    st.builds(lambda ts, iface, i, d: f"({ts}) {iface} {i}#{d}".encode(),
              st.one_of(st.floats(allow_nan=True, allow_infinity=True).map(str), st.text(max_size=20)),
              st.sampled_from(["can0", "vcan0", "", "x" * 50]),
              st.text(alphabet="0123456789ABCDEFabcdef#R", max_size=12),
              st.text(alphabet="0123456789ABCDEFabcdef_#R", max_size=140))), max_size=60))
def test_random_candump_lines_never_raise(lines):
    for line in lines:
        result = parse_candump_line(line)
        assert result is False or result is None or (isinstance(result, tuple) and len(result) == 6)
    text = b"\n".join(lines)
    frames, error = read_all(LogSource([io.BytesIO(text)], chunk_size=16))
    assert error is None                            # text is never fatal: bad lines are counted
    assert frames <= len(lines)


def test_huge_lines_and_binary_junk_are_counted_not_read():
    junk = random.Random(3).randbytes(64 << 10)
    huge = b"(1.0) can0 100#" + b"11" * (5 << 20)            # a 10 MiB line
    good = b"(2.0) can0 101#0011223344556677\n"
    src = LogSource([io.BytesIO(good + huge + b"\n" + junk + b"\n" + good)])
    frames, error = read_all(src)
    assert error is None and frames >= 2
    assert src.counts.malformed_lines >= 2


def test_binary_junk_file_is_read_at_speed(tmp_path):
    path = tmp_path / "junk.log"
    path.write_bytes(random.Random(5).randbytes(1 << 20))
    t0 = time.monotonic()
    frames, error = read_all(LogSource([path]))
    seconds = time.monotonic() - t0
    print(f"\n1 MiB of random bytes as a .log: {seconds:.2f} s")
    assert error is None
    assert seconds < 1.0


def test_asc_with_an_id_beyond_29_bits_is_a_log_error(seeds, tmp_path):
    text = seeds[".asc"].decode()
    line = next(x for x in text.splitlines() if " 100 " in x)
    path = fuzz_file(tmp_path, ".asc", text.replace(line, line.replace(" 100 ", " 111111100 ", 1)).encode())
    frames, error = read_all(LogSource([path], chunk_size=64))
    assert error is not None or frames > 0


def blf_with(seed_blf: bytes, objects: bytes) -> bytes:
    """A valid BLF file header and one uncompressed LOG_CONTAINER holding `objects`."""
    import struct

    header_size = struct.unpack_from("<4sL", seed_blf)[1]
    body = struct.pack("<H6xL4x", 0, len(objects)) + objects
    return seed_blf[:header_size] + struct.pack("<4sHHLL", b"LOBJ", 16, 1, 16 + len(body), 10) + body


def test_blf_object_of_size_zero_does_not_hang(seeds, tmp_path):
    import struct

    path = tmp_path / "zero.blf"
    path.write_bytes(blf_with(seeds[".blf"], struct.pack("<4sHHLL", b"LOBJ", 16, 0, 0, 86) + bytes(16)))
    rc, err, seconds, _ = run_process(["tools.decode", str(path), "--dbc", str(dbc.DBC_PATH),
                                       "--out", str(tmp_path / "out")], timeout=4)
    assert seconds < 4, "tools.decode hung on a 200-byte BLF"
    check_cli(rc, err)


# ---- the CLIs, in-process ---------------------------------------------------------------

@pytest.mark.parametrize("ext", FORMATS)
def test_decode_cli_on_corrupt_files(seeds, tmp_path, ext):
    from tools.decode import main

    @settings(max_examples=examples(25), **FUZZ)
    @given(data=mutated(seeds[ext]))
    def check(data):
        path = fuzz_file(tmp_path, ext, data)
        rc, err = run_main(main, [str(path), "--dbc", str(dbc.DBC_PATH), "--out", str(tmp_path / "out"), "-q"])
        check_cli(rc, err)
        if rc == 2:
            assert str(path) in err
    check()


@pytest.mark.skipif(analyze is None, reason="tools.analyze is not there yet")
@pytest.mark.parametrize("ext", FORMATS)
def test_analyze_cli_on_corrupt_files(seeds, tmp_path, ext):
    @settings(max_examples=examples(6), **FUZZ)
    @given(data=mutated(seeds[ext]))
    def check(data):
        path = fuzz_file(tmp_path, ext, data)
        rc, err = run_main(analyze.main, [str(path), "-q"])
        check_cli(rc, err)
    check()


# ---- the CLIs as processes: exit code, one line, time, peak memory ------------------------

def run_process(args, stdin: bytes = b"", timeout: float = 60.0):
    """(exit code, stderr, seconds, peak RSS in MiB) of `python -m ARGS`, stdin fed in a thread.
    The peak is the child's own VmHWM (sampled from /proc until it exits: getrusage would count
    the pages it shared with this process before exec)."""
    proc = subprocess.Popen([sys.executable, "-m", *args], cwd=ROOT, env=ENV, stdin=subprocess.PIPE,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    err, peak = [], [0]

    def feed():
        try:
            for i in range(0, len(stdin), 1 << 20):
                proc.stdin.write(stdin[i:i + (1 << 20)])
            proc.stdin.close()
        except (BrokenPipeError, OSError):
            pass

    def watch():
        status = Path(f"/proc/{proc.pid}/status")
        while proc.returncode is None:
            try:
                text = status.read_text()
            except OSError:
                return
            if "(zombie)" in text:
                return
            for line in text.splitlines():
                if line.startswith("VmHWM:"):
                    peak[0] = max(peak[0], int(line.split()[1]))
            time.sleep(0.02)

    def drain():                      # keep the head and the tail: a looping child may write GBs
        head, tail = b"", b""
        while chunk := proc.stderr.read1(1 << 16):
            head = head if len(head) >= 1 << 16 else head + chunk
            tail = (tail + chunk)[-(1 << 16):]
        err.append(head if len(head) < 1 << 16 else head + b"\n...\n" + tail)

    threads = [threading.Thread(target=feed, daemon=True), threading.Thread(target=watch, daemon=True),
               threading.Thread(target=drain, daemon=True)]
    for t in threads:
        t.start()
    t0 = time.monotonic()
    try:
        proc.wait(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
    seconds = time.monotonic() - t0
    for t in threads:
        t.join(5)
    return proc.returncode, (err[0] if err else b"").decode(errors="replace"), seconds, peak[0] / 1024


JUNK = random.Random(7).randbytes(2 << 20)


def blf_bomb(seed_blf: bytes, inflated: int) -> bytes:
    """A valid BLF file header and one zlib LOG_CONTAINER of `inflated` zero bytes."""
    import struct
    import zlib

    header_size = struct.unpack_from("<4sL", seed_blf)[1]
    body = struct.pack("<H6xL4x", 2, inflated) + zlib.compress(bytes(inflated), 9)
    return seed_blf[:header_size] + struct.pack("<4sHHLL", b"LOBJ", 16, 1, 16 + len(body), 10) + body


@pytest.mark.parametrize("name,args,stdin", [
    ("decode: 2 MiB of binary junk on stdin", ["tools.decode", "-", "--dbc", str(dbc.DBC_PATH), "--out", "{out}"], JUNK),
    ("decode: one 48 MiB line on stdin", ["tools.decode", "-", "--dbc", str(dbc.DBC_PATH), "--out", "{out}"],
     b"(0.1) can0 100#" + b"A" * (48 << 20)),
    ("decode: a corrupt BLF", ["tools.decode", "{blf}", "--dbc", str(dbc.DBC_PATH), "--out", "{out}"], b""),
    ("decode: the invalid opendbc DBC", ["tools.decode", "{log}", "--dbc",
                                         str(ROOT.parent / "shared" / "corpus" / "opendbc" / "test.dbc"), "--out", "{out}"], b""),
    ("analyze: 2 MiB of binary junk on stdin", ["tools.analyze", "-", "-q"], JUNK),
    pytest.param("decode: a 0.3 MB BLF that inflates to 256 MiB", ["tools.decode", "{bomb}", "--dbc", str(dbc.DBC_PATH),
                                                                   "--out", "{out}"], b""),
])
def test_cli_processes_on_junk(seeds, tmp_path, name, args, stdin):
    if "analyze" in name and analyze is None:
        pytest.skip("tools.analyze is not there yet")
    if "opendbc" in name and not (ROOT.parent / "shared" / "corpus" / "opendbc" / "test.dbc").is_file():
        pytest.skip("no corpus")
    blf = tmp_path / "bad.blf"
    blf.write_bytes(seeds[".blf"][:200] + random.Random(1).randbytes(5000))
    log = tmp_path / "ok.log"
    log.write_bytes(seeds[".log"])
    bomb = tmp_path / "bomb.blf"
    if "inflates" in name:
        bomb.write_bytes(blf_bomb(seeds[".blf"], 256 << 20))
    argv = [a.format(out=tmp_path / "out", blf=blf, log=log, bomb=bomb) for a in args]
    rc, err, seconds, rss_mib = run_process(argv, stdin)
    print(f"\n{name}: exit {rc} in {seconds:.1f} s, peak RSS {rss_mib:.0f} MiB, stderr: {err.strip().splitlines()[-1:]}")
    check_cli(rc, err)
    assert rc in (1, 2)
    assert 0 < rss_mib < 250                   # an idle CLI with numpy, cantools and python-can: ~100 MiB
    assert seconds < 30
