"""Tests of tools.logio.bulkdecode (== cantools, frame by frame) and the tools.decode CLI."""
import csv
import math
import subprocess
import sys
from pathlib import Path

import can
import cantools
import numpy as np
import pytest
from cantools.database.utils import start_bit
from hypothesis import given, settings, strategies as st

from tools.logio.bulkdecode import MessageDecoder
from tools.decode import format_column

ROOT = Path(__file__).resolve().parents[1]
CORPUS = Path(__file__).resolve().parents[2] / "shared" / "corpus"
CORPUS_DBCS = ["cantools/abs.dbc", "cantools/fd_test.dbc", "cantools/motohawk.dbc",
               "cantools/multiplex_2.dbc", "motec/sample_can_spec.dbc",
               "opendbc/toyota_prius_2010_pt.dbc", "savvycan/LeafPowertrainBus.dbc"]

SYNTH_DBC = """VERSION ""
NS_ :
BS_:
BU_: ECU
BO_ 256 Floats: 8 ECU
 SG_ F32 : 0|32@1- (1,0) [0|0] "" ECU
 SG_ F32B : 39|32@0- (0.5,1) [0|0] "" ECU
BO_ 257 F64: 8 ECU
 SG_ D : 0|64@1- (1,0) [0|0] "" ECU
BO_ 258 F64BE: 8 ECU
 SG_ D : 7|64@0- (2,0.25) [0|0] "" ECU
BO_ 259 U64: 8 ECU
 SG_ U : 0|64@1+ (1,0) [0|0] "" ECU
BO_ 260 S64BE: 8 ECU
 SG_ S : 7|64@0- (1,0) [0|0] "" ECU
BO_ 261 BigInt: 8 ECU
 SG_ U : 0|64@1+ (3,-7) [0|0] "" ECU
BO_ 262 Mixed: 7 ECU
 SG_ A : 3|12@1- (2,0.5) [0|0] "" ECU
 SG_ B : 20|13@0+ (0.001,-4) [0|0] "" ECU
 SG_ C : 32|20@1- (7,3) [0|0] "" ECU
 SG_ E : 55|1@0+ (1,0) [0|0] "" ECU
BO_ 263 MuxChoices: 8 ECU
 SG_ M M : 0|8@1+ (1,0) [0|0] "" ECU
 SG_ X m3 : 8|16@1- (0.1,0) [0|0] "" ECU
 SG_ Y m5 : 15|16@0+ (1,0) [0|0] "" ECU
 SG_ Z m3 : 40|24@1+ (1,0) [0|0] "" ECU
BO_ 264 MuxOffset: 8 ECU
 SG_ M M : 0|4@1+ (2,1) [0|0] "" ECU
 SG_ P m3 : 8|8@1- (0.5,0) [0|0] "" ECU
 SG_ Q m7 : 8|8@1+ (1,0) [0|0] "" ECU
BO_ 2147484000 FDLong: 64 ECU
 SG_ Lo : 0|8@1+ (1,0) [0|0] "" ECU
 SG_ Hi : 500|12@1+ (1,0) [0|0] "" ECU
 SG_ HiBE : 487|16@0- (0.5,0) [0|0] "" ECU
 SG_ Mid64 : 256|64@1+ (1,0) [0|0] "" ECU
BO_ 2147484001 FDCross: 16 ECU
 SG_ Cross : 4|64@1+ (1,0) [0|0] "" ECU
VAL_ 263 M 3 "three" 5 "five" 7 "seven" ;
SIG_VALTYPE_ 256 F32 : 1;
SIG_VALTYPE_ 256 F32B : 1;
SIG_VALTYPE_ 257 D : 2;
SIG_VALTYPE_ 258 D : 2;
"""


@pytest.fixture
def corpus():
    if not CORPUS.is_dir():
        pytest.skip(f"public test corpus not found at {CORPUS} (shared/corpus next to the repo)")
    return CORPUS


def _set_raw(row: np.ndarray, sig, length: int, raw: int) -> None:
    mask = (1 << sig.length) - 1
    raw &= mask
    if sig.byte_order == "little_endian":
        v = int.from_bytes(row.tobytes(), "little") & ~(mask << sig.start) | raw << sig.start
        row[:] = np.frombuffer(v.to_bytes(length, "little"), np.uint8)
    else:
        shift = 8 * length - start_bit(sig) - sig.length
        v = int.from_bytes(row.tobytes(), "big") & ~(mask << shift) | raw << shift
        row[:] = np.frombuffer(v.to_bytes(length, "big"), np.uint8)


def random_payloads(msg, n=300, seed=0) -> np.ndarray:
    """Random payloads; for 2 of 3 frames every multiplexer gets a value the DBC knows."""
    rng = np.random.default_rng(seed)
    data = rng.integers(0, 256, (n, msg.length), dtype=np.uint8)
    for mux in (s for s in msg.signals if s.is_multiplexer and s.length <= 16):
        ids = {i for s in msg.signals if s.multiplexer_signal == mux.name for i in s.multiplexer_ids}
        raws = [r for r in range(1 << mux.length)
                if int(mux.conversion.raw_to_scaled(r, False)) in ids]
        for i in np.flatnonzero(rng.random(n) < 2 / 3) if raws else []:
            _set_raw(data[i], mux, msg.length, int(rng.choice(raws)))
    return data


def _equal(got, want) -> bool:
    if isinstance(want, float) and math.isnan(want):
        return isinstance(got, float) and math.isnan(got)
    return got == want


def assert_same_as_cantools(db, msg, data):
    dec = MessageDecoder(msg)
    res = dec.decode(data)
    valid = 0
    for i, row in enumerate(data):
        try:
            want = db.decode_message(msg.frame_id, row.tobytes(), decode_choices=False,
                                     scaling=True, force_extended_id=msg.is_extended_frame)
        except cantools.database.DecodeError:
            assert not res.valid[i], (msg.name, i)
            continue
        valid += 1
        assert res.valid[i], (msg.name, i)
        for name in dec.names:
            got = res[name][i]
            got = got.item() if isinstance(got, np.generic) else got
            if name in want:
                assert _equal(got, want[name]), (msg.name, name, i, got, want[name])
                assert res.present.get(name, res.valid)[i]
            else:
                assert isinstance(got, float) and math.isnan(got), (msg.name, name, i, got)
                assert not res.present[name][i]
    return dec, valid


def test_corpus_dbcs_load_except_the_invalid_one(corpus):
    for path in sorted(corpus.rglob("*.dbc")):
        name = str(path.relative_to(corpus))
        if name == "opendbc/test.dbc":
            with pytest.raises(cantools.database.UnsupportedDatabaseFormatError):
                cantools.database.load_file(path, strict=True)
        else:
            assert name in CORPUS_DBCS and cantools.database.load_file(path, strict=True).messages


@pytest.mark.parametrize("name", CORPUS_DBCS)
def test_bulk_decode_equals_cantools_on_corpus_dbcs(corpus, name):
    db = cantools.database.load_file(corpus / name, strict=True)
    for k, msg in enumerate(db.messages):
        dec, valid = assert_same_as_cantools(db, msg, random_payloads(msg, seed=k))
        assert valid > 0 or msg.is_container, msg.name
        if msg.is_multiplexed() and msg.name in ("BREMSE_52", "Shared", "Normal"):
            assert dec.fast


def test_bulk_decode_equals_cantools_on_edge_cases(tmp_path):
    path = tmp_path / "synth.dbc"
    path.write_text(SYNTH_DBC)
    db = cantools.database.load_file(path, strict=True)
    paths = {}
    for k, msg in enumerate(db.messages):
        dec, valid = assert_same_as_cantools(db, msg, random_payloads(msg, n=500, seed=k))
        paths[msg.name] = dec.fast
        assert valid > 0
    assert paths == {"Floats": True, "F64": True, "F64BE": True, "U64": True, "S64BE": True,
                     "BigInt": True, "Mixed": True, "MuxChoices": True, "MuxOffset": True,
                     "FDLong": True, "FDCross": False}
    res = MessageDecoder(db.get_message_by_name("BigInt")).decode(np.full((2, 8), 255, np.uint8))
    assert res["U"].dtype == object and res["U"][0] == (2 ** 64 - 1) * 3 - 7


def test_nested_mux_falls_back(corpus):
    db = cantools.database.load_file(corpus / "cantools/multiplex_2.dbc", strict=True)
    dec = MessageDecoder(db.get_message_by_name("Extended"))
    assert not dec.fast and "multiplexer" in dec.fallback_reason


def test_short_frames_are_rejected(corpus):
    db = cantools.database.load_file(corpus / "motec/sample_can_spec.dbc", strict=True)
    dec = MessageDecoder(db.get_message_by_name("ID_154"))         # 7 bytes
    data = np.zeros((3, 8), np.uint8)
    res = dec.decode(data, dlc=np.array([7, 6, 8]))
    assert res.short.tolist() == [False, True, False] and res.valid.tolist() == [True, False, True]
    with pytest.raises(ValueError):
        dec.decode(np.zeros((3, 4), np.uint8))


@settings(max_examples=300, deadline=None)
@given(st.lists(st.floats(allow_nan=False, width=64), min_size=1, max_size=100),
       st.sampled_from([1, 70, 300]))
def test_format_column_round_trips(values, repeat):
    arr = np.array(values * repeat, dtype=np.float64)
    cells = format_column(arr)
    back = np.array([float(c) for c in cells])
    assert np.array_equal(back.view(np.uint64), arr.view(np.uint64))


def test_format_column_timestamps_and_ints():
    ts = np.array([1631416514.717133, 1631416514.7, 0.000123] * 30)
    assert [float(c) for c in format_column(ts)] == ts.tolist()
    assert format_column(np.array([1.0, np.nan, 3.0]), np.array([True, False, True]), True) == \
        ["1", "", "3"]


# --------------------------------------------------------------------------- CLI
def run_cli(*args, stdin=None):
    proc = subprocess.run([sys.executable, "-m", "tools.decode", *map(str, args)], cwd=ROOT,
                          input=stdin, capture_output=True, timeout=300)
    err = proc.stderr.decode()
    assert "Traceback" not in err, err
    return proc.returncode, err


def reference_rows(db, log):
    """Per-frame python-can + cantools reference: {message: [(timestamp, values)]}."""
    rows = {}
    for m in can.LogReader(str(log)):
        if m.is_error_frame or m.is_remote_frame or m.is_fd:
            continue
        try:
            values = db.decode_message(m.arbitration_id, bytes(m.data), decode_choices=False)
        except (KeyError, cantools.database.DecodeError):
            continue
        msg = db.get_message_by_frame_id(m.arbitration_id | (0x80000000 if m.arbitration_id > 0x7FF else 0))
        rows.setdefault(msg.name, []).append((m.timestamp, values))
    return rows


def assert_csvs_match(out: Path, db, log):
    ref = reference_rows(db, log)
    assert sorted(p.stem for p in out.glob("*.csv")) == sorted(ref)
    cells = 0
    for name, want in ref.items():
        msg = db.get_message_by_name(name)
        with open(out / f"{name}.csv", newline="") as f:
            table = list(csv.reader(f))
        assert table[0] == ["timestamp"] + [s.name for s in msg.signals]
        assert len(table) - 1 == len(want), name
        for row, (ts, values) in zip(table[1:], want):
            assert float(row[0]) == ts
            for sig, cell in zip(msg.signals, row[1:]):
                if sig.name not in values:
                    assert cell == ""
                elif isinstance(values[sig.name], int):
                    assert int(cell) == values[sig.name]
                else:
                    assert _equal(float(cell), values[sig.name]), (name, sig.name, cell)
                cells += 1
    return cells


@pytest.mark.parametrize("log,dbc", [("motec/can_sample_first6s.log", "motec/sample_can_spec.dbc"),
                                     ("cantools/candump-2021-01-04_180521.log", "cantools/abs.dbc")])
def test_cli_real_logs_match_cantools(corpus, tmp_path, log, dbc):
    rc, err = run_cli(corpus / log, "--dbc", corpus / dbc, "--out", tmp_path, "-q")
    assert rc == 0, err
    db = cantools.database.load_file(corpus / dbc, strict=True)
    assert assert_csvs_match(tmp_path, db, corpus / log) > 0
    stats = err.strip().splitlines()[-1]
    assert stats.startswith("stats: ") and "frames/s=" in stats
    if "candump" in log:                 # 8-digit IDs of 11-bit messages
        assert "extended_flag_mismatch=10" in stats and "decoded=10" in stats


def test_cli_small_chunks_and_stdin_give_identical_files(corpus, tmp_path):
    log, dbc = corpus / "motec/can_sample_first6s.log", corpus / "motec/sample_can_spec.dbc"
    assert run_cli(log, "--dbc", dbc, "--out", tmp_path / "a", "-q")[0] == 0
    assert run_cli(log, "--dbc", dbc, "--out", tmp_path / "b", "--chunk-size", "97")[0] == 0
    assert run_cli("-", "--dbc", dbc, "--out", tmp_path / "c", stdin=log.read_bytes())[0] == 0
    for f in (tmp_path / "a").glob("*.csv"):
        assert f.read_bytes() == (tmp_path / "b" / f.name).read_bytes() == \
            (tmp_path / "c" / f.name).read_bytes()


def test_cli_multiplexed_log_has_empty_cells(corpus, tmp_path):
    dbc = corpus / "cantools/multiplex_2.dbc"
    db = cantools.database.load_file(dbc, strict=True)
    lines = []
    for k, name in enumerate(["Shared", "Normal", "Extended"]):
        msg = db.get_message_by_name(name)
        for i, row in enumerate(random_payloads(msg, n=200, seed=k)):
            lines.append(f"({1000 + 3 * i + k}.{i:06d}) can0 {msg.frame_id:08X}#{row.tobytes().hex()}")
    log = tmp_path / "mux.log"
    log.write_text("\n".join(lines) + "\n")
    rc, err = run_cli(log, "--dbc", dbc, "--out", tmp_path / "out")
    assert rc == 0, err
    assert assert_csvs_match(tmp_path / "out", db, log) > 0
    assert ",," in (tmp_path / "out" / "Shared.csv").read_text() or \
        ",\n" in (tmp_path / "out" / "Shared.csv").read_text()


def test_cli_bad_dbc_exit_2(corpus, tmp_path):
    rc, err = run_cli(corpus / "icsim/sample-can.log", "--dbc", corpus / "opendbc/test.dbc",
                      "--out", tmp_path)
    assert rc == 2
    assert err.strip().splitlines()[-1].startswith(f"error: {corpus / 'opendbc/test.dbc'}: ")
    rc, err = run_cli(corpus / "icsim/sample-can.log", "--dbc", corpus / "README.md", "--out", tmp_path)
    assert rc == 2 and err.strip().splitlines()[-1].startswith("error: ")


@pytest.mark.parametrize("case", ["missing", "suffix", "junk_blf", "no_dbc", "parquet", "args"])
def test_cli_bad_input_exit_2(corpus, tmp_path, case):
    dbc, log = corpus / "cantools/abs.dbc", corpus / "cantools/candump-2021-01-04_180521.log"
    args = [log, "--dbc", dbc, "--out", tmp_path / "o"]
    if case == "missing":
        args[0] = tmp_path / "nope.log"
    elif case == "suffix":
        args[0] = tmp_path / "x.txt"
        args[0].write_text("hi")
    elif case == "junk_blf":
        args[0] = tmp_path / "j.blf"
        args[0].write_bytes(b"\x13\x37" * 300)
    elif case == "no_dbc":
        args[2] = tmp_path / "nope.dbc"
    elif case == "parquet":
        try:
            import pyarrow  # noqa: F401
            pytest.skip("pyarrow is installed")
        except ImportError:
            args += ["--format", "parquet"]
    elif case == "args":
        args = [log, "--out", tmp_path]
    rc, err = run_cli(*args)
    last = err.strip().splitlines()[-1]
    assert rc == 2 and last.startswith("error: "), err
    if case == "parquet":
        assert last == "error: pyarrow is not installed: pip install pyarrow"


def test_cli_nothing_decodable_exit_1(corpus, tmp_path):
    log = tmp_path / "other.log"
    log.write_text("(1.0) can0 7AB#0102\n(2.0) can0 1234ABCD#01\n")
    rc, err = run_cli(log, "--dbc", corpus / "cantools/abs.dbc", "--out", tmp_path / "o")
    assert rc == 1 and "no frame matched the DBC" in err and "0x7AB" in err
    rc, err = run_cli(corpus / "python-can/test_CanErrorFrames.asc", "--dbc",
                      corpus / "cantools/abs.dbc", "--out", tmp_path / "o")
    assert rc == 1 and err.strip().splitlines()[-1].startswith("error: ")
    assert not list((tmp_path / "o").glob("*.csv"))
