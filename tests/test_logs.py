"""Tests of tools.logio: corpus logs, the candump parser, robustness."""
import gzip
import io
import math
from pathlib import Path

import can
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from tools.logio.base import BLOCK, KIND_DATA, KIND_ERROR, KIND_FD, KIND_REMOTE, LogError
from tools.logio.candump import parse_candump_line
from tools.logio.readers import LogSource, iter_can_messages, read_frames

CORPUS = Path(__file__).resolve().parents[2] / "shared" / "corpus"


@pytest.fixture
def corpus():
    if not CORPUS.is_dir():
        pytest.skip(f"public test corpus not found at {CORPUS} (shared/corpus next to the repo)")
    return CORPUS


def read_all(source, **kw):
    reader = LogSource(source, **kw)
    chunks = list(reader)
    cols = {c: np.concatenate([getattr(ch, c) for ch in chunks]) if chunks else np.array([])
            for c in ("timestamp", "arbitration_id", "is_extended", "dlc", "data", "kind")}
    cols["payloads"] = [ch.payload(i) for ch in chunks for i in range(len(ch))]
    return reader, cols


def text(lines: str, **kw):
    return read_all(io.BytesIO(lines.encode() if isinstance(lines, str) else lines), **kw)


# (read, data, error_frames, remote_frames, fd_frames) as python-can classifies the frames
EXPECTED = {
    "cantools/candump-2021-01-04_180521.log": (10, 10, 0, 0, 0),
    "icsim/sample-can.log": (6158, 6158, 0, 0, 0),
    "motec/can_sample_first6s.log": (5488, 5488, 0, 0, 0),
    "python-can/issue_1256.asc": (1457, 1457, 0, 0, 0),
    "python-can/logfile.asc": (20, 10, 4, 3, 3),   # incl. a CAN FD error frame and FD remote
    "python-can/test_CanErrorFrames.asc": (4, 0, 4, 0, 0),
    "python-can/test_CanFdMessage64.asc": (2, 0, 0, 0, 2),
    "python-can/test_CanMessage.blf": (2, 2, 0, 0, 0),
    "python-can/test_CanFdMessage64.blf": (2, 0, 0, 0, 2),
    "python-can/test_CanErrorFrameExt.blf": (2, 0, 2, 0, 0),
    "python-can/test_CanMessage_V1_1.trc": (11, 10, 0, 1, 0),
    "python-can/test_CanMessage_V2_1.trc": (11, 10, 0, 1, 0),
}


@pytest.mark.parametrize("name", sorted(EXPECTED))
def test_corpus_log_counts(corpus, name):
    reader, cols = read_all(corpus / name)
    c = reader.counts
    assert (c.read, c.data, c.error_frames, c.remote_frames, c.fd_frames) == EXPECTED[name]
    assert c.malformed_lines == 0 and not reader.warnings
    assert cols["data"].shape == (c.read, 8)
    assert (cols["kind"] == KIND_DATA).sum() == c.data


def test_every_corpus_log_reads(corpus):
    found = [p for p in sorted(corpus.rglob("*")) if p.suffix in (".log", ".asc", ".blf", ".trc")]
    assert {str(p.relative_to(corpus)) for p in found} >= set(EXPECTED)
    for path in found:
        reader = LogSource(path)
        assert sum(len(c) for c in reader) == reader.counts.read > 0, path


def test_directory_source_reads_supported_files_sorted(corpus):
    reader, cols = read_all(corpus / "python-can")
    assert reader.counts.read == sum(v[0] for k, v in EXPECTED.items() if k.startswith("python-can"))
    names = [p.name for p in reader.sources]
    assert names == sorted(names) and "test_CanMessage.blf" in names


@pytest.mark.parametrize("name", ["motec/can_sample_first6s.log", "icsim/sample-can.log",
                                  "cantools/candump-2021-01-04_180521.log"])
@pytest.mark.parametrize("chunk_size", [262144, 1000])
def test_candump_parser_agrees_with_python_can(corpus, name, chunk_size):
    _, cols = read_all(corpus / name, chunk_size=chunk_size)
    ref = list(can.LogReader(str(corpus / name)))
    assert len(ref) == len(cols["kind"])
    assert cols["timestamp"].tolist() == [m.timestamp for m in ref]
    assert cols["arbitration_id"].tolist() == [m.arbitration_id for m in ref]
    assert cols["is_extended"].tolist() == [m.is_extended_id for m in ref]
    assert cols["dlc"].tolist() == [m.dlc for m in ref]
    assert cols["payloads"] == [bytes(m.data) for m in ref]
    assert (cols["kind"] == KIND_DATA).all()


def test_vectorised_and_per_line_parsers_agree(corpus):
    raw = (corpus / "icsim/sample-can.log").read_bytes()
    _, cols = text(raw)
    for k, line in enumerate(raw.splitlines()):
        ts, can_id, ext, kind, dlc, payload = parse_candump_line(line)
        assert (ts, can_id, ext, kind, dlc, payload) == (
            cols["timestamp"][k], cols["arbitration_id"][k], cols["is_extended"][k],
            cols["kind"][k], cols["dlc"][k], cols["payloads"][k])


def test_gzip_and_stdin_sources(corpus, tmp_path):
    src = corpus / "motec/can_sample_first6s.log"
    gz = tmp_path / "x.log.gz"
    gz.write_bytes(gzip.compress(src.read_bytes()))
    _, plain = read_all(src)
    _, zipped = read_all(gz)
    _, piped = read_all("-", stdin=io.BytesIO(src.read_bytes()))
    for other in (zipped, piped):
        assert np.array_equal(plain["timestamp"], other["timestamp"])
        assert np.array_equal(plain["data"], other["data"])
    asc = tmp_path / "y.asc.gz"
    asc.write_bytes(gzip.compress((corpus / "python-can/logfile.asc").read_bytes()))
    assert LogSource(asc).__next__().kind.size == 20


def test_error_frame_flag_quirk():
    line = "(1.0) vcan0 20000040#0000000000000000\n"
    _, cols = text(line)
    assert cols["kind"].tolist() == [KIND_ERROR] and cols["arbitration_id"].tolist() == [0x40]
    # python-can 4.6.1 only flags it when CAN_ERR_BUSERROR (0x80) is also set
    assert parse_candump_line(line.encode())[3] == KIND_ERROR


def test_extended_flag_from_digit_count():
    _, cols = text("(1.0) vcan0 00000343#01\n(2.0) vcan0 343#01\n(3.0) vcan0 1FFFFFFF#\n")
    assert cols["is_extended"].tolist() == [True, False, True]
    assert cols["arbitration_id"].tolist() == [0x343, 0x343, 0x1FFFFFFF]
    assert cols["dlc"].tolist() == [1, 1, 0]


def test_remote_fd_and_len8_dlc_log_lines():
    reader, cols = text("(1.0) c 123#R\n(1.1) c 123#R5\n(1.2) c 12345678##1" + "AB" * 12
                        + "\n(1.3) c 321##0\n(1.4) c 123#0102030405060708_C\n")
    assert cols["kind"].tolist() == [KIND_REMOTE, KIND_REMOTE, KIND_FD, KIND_FD, KIND_DATA]
    assert cols["dlc"].tolist() == [0, 5, 12, 0, 8]
    assert cols["payloads"][2] == b"\xab" * 12 and not cols["data"][2].any()
    assert (reader.counts.remote_frames, reader.counts.fd_frames) == (2, 2)


def test_default_view_with_and_without_timestamps():
    _, cols = text(
        "  can0  123   [8]  01 02 03 04 05 06 07 08\n"
        "(1631416514.123456)  can0  1F334455   [3]  01 02 03\n"
        "(000.000123)  can0  123   [2]  0A 0B   '..'\n"
        "(2021-09-12 05:15:14.5)  can0  123   [2]  remote request\n"
        " (1.5)  can0  RX - -  7FF   [1]  FF\n"
        "  can0  123  [12]  01 02 03 04 05 06 07 08 09 0A 0B 0C\n"
        "  vcan0  20000004   [8]  00 04 00 00 00 00 00 00   ERRORFRAME\n"
        "\tcontroller-problem{rx-error-warning}\n")
    assert cols["kind"].tolist() == [KIND_DATA, KIND_DATA, KIND_DATA, KIND_REMOTE, KIND_DATA,
                                     KIND_FD, KIND_ERROR]
    ts = cols["timestamp"].tolist()
    assert math.isnan(ts[0]) and math.isnan(ts[5]) and math.isnan(ts[6])
    assert ts[1] == 1631416514.123456 and ts[2] == 0.000123 and ts[4] == 1.5
    assert cols["payloads"][0] == bytes(range(1, 9)) and cols["payloads"][2] == b"\x0a\x0b"
    assert cols["is_extended"].tolist()[:2] == [False, True]
    assert cols["arbitration_id"].tolist()[6] == 4 and cols["dlc"].tolist()[3] == 2


def test_malformed_huge_and_binary_lines_are_counted_not_fatal():
    good = "(1.0) can0 123#01\n"
    bad = ["garbage", "(1.0) can0 FFF#00", "(1.0) can0 123#0", "(1.0) can0 0x1#00",
           "(nan) can0 123#01", "(1.0) can0 123#01 X", "(1.0) can0 123#" + "00" * 9,
           "(1.0) can0 800000000#00", "(1.0) can0 12#R99", "  can0 123 [3] 01 02",
           "(1.0) can0 123 [8] 01 02 03 04 05 06 07 08 junk", "x" * 5000]
    blob = (good + "\n".join(bad) + "\n" + good).encode() + b"\x00\xff\xfe\x80junk\n\n\r\n"
    blob += b"A" * (3 * BLOCK) + b"\n" + good.encode() + b"\x80" * 10
    reader, cols = text(blob)
    assert reader.counts.malformed_lines == len(bad) + 3
    assert cols["arbitration_id"].tolist() == [0x123] * 3


def test_crlf_and_missing_final_newline():
    _, cols = text("(1.0) can0 123#01\r\n(2.0) can0 124#0203")
    assert cols["arbitration_id"].tolist() == [0x123, 0x124]
    assert cols["payloads"] == [b"\x01", b"\x02\x03"]


def test_chunking_keeps_order_and_long_payloads():
    lines = "".join(f"({i}.5) c {i % 0x7FF:03X}##0{i % 256:02X}{'00' * 11}\n" if i % 3 == 0
                    else f"({i}.5) c {i % 0x7FF:03X}#{i % 256:02X}\n" for i in range(100))
    _, whole = text(lines)
    reader, parts = text(lines, chunk_size=7)
    assert [len(c) for c in LogSource(io.BytesIO(lines.encode()), chunk_size=7)][:2] == [7, 7]
    assert whole["payloads"] == parts["payloads"] and reader.counts.fd_frames == 34
    assert np.array_equal(whole["timestamp"], parts["timestamp"])


def test_bad_sources_raise_log_error(tmp_path, corpus):
    with pytest.raises(LogError, match="no such file"):
        LogSource(tmp_path / "missing.log")
    (tmp_path / "x.txt").write_text("hello")
    with pytest.raises(LogError, match=r"supported: .*\.asc.*\.blf"):
        LogSource(tmp_path / "x.txt")
    with pytest.raises(LogError, match="no supported log"):
        LogSource(tmp_path)
    (tmp_path / "junk.blf").write_bytes(b"\x00\x01garbage" * 50)
    (tmp_path / "junk.asc").write_bytes(bytes(range(256)) * 4)
    for name in ("junk.blf", "junk.asc"):
        with pytest.raises(LogError) as err:
            list(LogSource(tmp_path / name))
        assert str(err.value).startswith(str(tmp_path / name) + ": ") and "\n" not in str(err.value)
    (tmp_path / "bad.log.gz").write_bytes(b"not gzip at all")
    with pytest.raises(LogError):
        list(LogSource(tmp_path / "bad.log.gz"))


def test_error_in_asc_keeps_frames_read_before(tmp_path, corpus):
    good = (corpus / "python-can/issue_1256.asc").read_text()
    head, tail = good.split("\n", 200)[:200], good.split("\n")[200:]
    bad = tmp_path / "cut.asc"
    bad.write_text("\n".join(head + ["   1.0 1  123  Rx d 8 zz zz zz zz zz zz zz zz"] + tail))
    got = []
    with pytest.raises(LogError, match="cut.asc"):
        for chunk in LogSource(bad):
            got.append(len(chunk))
    assert sum(got) > 0


@pytest.mark.parametrize("cut", [0, 10, 100, 300, 400, 500, -1])
def test_truncated_blf_gives_partial_data_or_log_error(corpus, tmp_path, cut):
    data = (corpus / "python-can/test_CanFdMessage64.blf").read_bytes()
    path = tmp_path / "cut.blf"
    path.write_bytes(data[:cut])
    try:
        reader = LogSource(path)
        n = sum(len(c) for c in reader)
    except LogError as exc:
        assert str(exc).startswith(str(path))
        return
    assert n <= 2 and reader.warnings and "truncated" in reader.warnings[0]


def test_iter_can_messages(corpus):
    msgs = list(iter_can_messages(corpus / "motec/can_sample_first6s.log"))
    ref = list(can.LogReader(str(corpus / "motec/can_sample_first6s.log")))
    assert all(a.equals(b, timestamp_delta=0, check_channel=False) for a, b in zip(msgs, ref))
    assert len(msgs) == len(ref)
    errs = list(iter_can_messages(io.BytesIO(b"(1.0) vcan0 20000040#0000000000000000\n"
                                             b"(2.0) vcan0 123##1" + b"11" * 16 + b"\n")))
    assert errs[0].is_error_frame and errs[1].is_fd and bytes(errs[1].data) == b"\x11" * 16
    assert sum(m.is_error_frame for m in iter_can_messages(corpus / "python-can/logfile.asc")) == 4


def test_read_frames_returns_iterator_with_counts(corpus):
    frames = read_frames(corpus / "icsim/sample-can.log", chunk_size=1000)
    assert len(next(frames)) == 1000
    for _ in frames:
        pass
    assert frames.counts.read == 6158 and frames.counts.as_dict()["data"] == 6158


# ---------------------------------------------------------------- property tests
_frames = st.tuples(st.integers(0, 10 ** 10), st.integers(0, 999999), st.booleans(),
                    st.integers(0, 0x1FFFFFFF), st.binary(max_size=8))


@settings(max_examples=300, deadline=None)
@given(st.lists(_frames, max_size=30))
def test_fast_path_matches_expected_values(frames):
    lines, want = [], []
    for sec, usec, ext, can_id, payload in frames:
        can_id = can_id if ext else can_id & 0x7FF
        ident = f"{can_id:08X}" if ext else f"{can_id:03X}"
        lines.append(f"({sec}.{usec:06d}) can0 {ident}#{payload.hex().upper()}\n")
        want.append((float(f"{sec}.{usec:06d}"), can_id, ext, payload))
    reader, cols = text("".join(lines))
    got = list(zip(cols["timestamp"].tolist(), cols["arbitration_id"].tolist(),
                   cols["is_extended"].tolist(), cols["payloads"]))
    for (t, i, e, p), (wt, wi, we, wp) in zip(got, want):
        assert (t, e) == (wt, we)
        if we and wi & 0x20000000:     # error flag: error frame with the class bits
            assert i == wi & 0x1FFFFFFF
        else:
            assert (i, p) == (wi, wp)
    assert len(got) == len(want) and reader.counts.malformed_lines == 0


_junk = st.lists(st.one_of(
    st.sampled_from(["(", ")", "#", "##", "R", " ", "  ", "\t", "[8]", "[12]", "can0", "vcan0",
                     "123", "00000343", "20000040", "FFF", "01", "ZZ", ".", "1631416514.1",
                     "remote", "request", "ERRORFRAME", "'..'", "\r", "\n", "_C", "-", "RX"]),
    st.text(max_size=6), st.binary(max_size=6).map(lambda b: b.decode("latin-1"))), max_size=25)


@settings(max_examples=400, deadline=None)
@given(st.lists(_junk, max_size=12))
def test_fuzz_candump_lines_never_raise(lines):
    blob = "\n".join("".join(parts) for parts in lines).encode("utf-8", "surrogatepass")
    try:
        reader, cols = text(blob)
    except LogError:
        return
    c = reader.counts
    assert c.read == len(cols["kind"]) == c.data + c.error_frames + c.remote_frames + c.fd_frames
    for line in blob.split(b"\n"):
        assert parse_candump_line(line) in (None, False) or len(parse_candump_line(line)) == 6
