"""The damper's trend per vehicle (tools.fleet.trend) on a synthetic fleet with known truth
(tools.fleet.generate, analysed by tools.analyze), and its numeric parts on series with a
known answer."""
import json
import math

import numpy as np
import pytest

from tools.fleet import generate, trend
from tools.fleet.trend import TrendConfig, drift_test, drift_threshold, step_test, theil_sen

# 5 vehicles × 3 days × 12 starts (2 ageing at ~−15 % Keq per 100 starts, 1 with a −30 % step):
# and a short stop (0.3 s) and rest (0.1 s): 34 s wall, ~22 s CPU on the 2 cores at load 5
FLEET = ["--vehicles", "5", "--days", "3", "--starts-per-day", "12", "--ageing", "2", "--steps", "1", "--idle", "0.2",
         "--rest", "0.1", "--stop", "0.3",
         "--wear-pct", "-15", "--seed", "1", "--workers", "2", "-q"]
KIND_TO_FLAG = {"ageing": "drift", "step": "step", "none": None}


@pytest.fixture(scope="module")
def fleet(tmp_path_factory):
    """The synthetic fleet, analysed by the fleet runner itself (tools.fleet.runner on a process
    pool of 2): the rows are the table's rows."""
    from tools.fleet.discover import AnalysisOptions, discover
    from tools.fleet.runner import run_fleet
    out = tmp_path_factory.mktemp("fleet")
    assert generate.main([str(out), *FLEET]) == 0
    truth = json.loads((out / "truth.json").read_text())
    rows = run_fleet(discover(out, AnalysisOptions()), workers=2).rows
    return out, truth, rows, trend.analyse(rows)


def test_trend_flags_exactly_the_ageing_and_stepped_vehicles(fleet):
    _, truth, rows, result = fleet
    kinds = {v: t["kind"] for v, t in truth["vehicles"].items()}
    assert sorted(set(kinds.values())) == ["ageing", "none", "step"]
    assert {v: e["flag"] for v, e in result["vehicles"].items()} == {v: KIND_TO_FLAG[k] for v, k in kinds.items()}
    for v, e in result["vehicles"].items():
        assert e["n_starts"] == truth["vehicles"][v]["n_starts"]
        # the ECU quarantines the first learned values after a step (a 30 % jump), no others
        assert e["n_skipped"] <= (3 if kinds[v] == "step" else 0)
        if kinds[v] == "step":
            first, found = e["step_window"]
            assert first <= truth["vehicles"][v]["step_at"] <= found == e["step_at"]
            keq = e["tests"]["keq"]["step"]
            assert keq["relative_size"] == pytest.approx(-0.30, abs=0.03)
    assert result["false_alarm_rate"]["fleet_bound"] == pytest.approx(5 * result["false_alarm_rate"]["per_vehicle"])


def test_slopes_lie_within_their_sigma_of_the_truth(fleet):
    """Every quantity against its truth: the plant's (truth.json) and, for the resonance, the
    trend of the CWT peak of the plant's true torque (generate.table_truth_slopes), which shares
    the estimate's start-to-start scatter; where the drivetrain does not wear (unchanged and
    stepped vehicles) the resonance's expected slope, 0, too: that checks its σ."""
    _, truth, rows, result = fleet
    resonance_truth = generate.table_truth_slopes(rows)
    z = []
    for v, e in result["vehicles"].items():
        true = {**truth["vehicles"][v]["slopes_per_1000_starts"], **resonance_truth[v]}
        for q in trend.QUANTITIES:
            s = e["slopes"][q]
            z.append((s["per_1000_starts"] - true[q]) / s["sigma"])
        if truth["vehicles"][v]["kind"] != "ageing":
            s = e["slopes"]["resonance_frequency_hz"]
            z.append(s["per_1000_starts"] / s["sigma"])
    z = np.abs(z)
    # the target is 2σ; of 23 comparisons, 3 or more beyond 2σ has P ≈ 0.08 for a true σ
    assert np.all(z < 3.0) and np.sum(z > 2.0) <= 2, np.round(z, 2)


def test_report_files(fleet, tmp_path):
    _, truth, rows, result = fleet
    written = trend.write_report(rows, tmp_path / "report")
    doc = json.loads((tmp_path / "report" / "trend.json").read_text())
    assert set(doc["vehicles"]) == set(truth["vehicles"])
    one = next(iter(doc["vehicles"].values()))
    assert {"flag", "slopes", "n_starts", "reasons", "step_at"} <= set(one)
    assert {"per_1000_starts", "sigma"} <= set(one["slopes"]["keq"])
    assert {p.name for p in (tmp_path / "report").glob("*.png")} == {f"{v}.png" for v in truth["vehicles"]} | {"fleet.png"}
    md = (tmp_path / "report" / "report.md").read_text()
    flagged = [v for v, e in written["vehicles"].items() if e["flag"]]
    assert all(f"### {v}: " in md for v in flagged) and md.count("### ") == len(flagged)


# ------------------------------------------------------------------ the numeric parts

def test_theil_sen_sigma_is_calibrated_on_independent_noise():
    rng = np.random.default_rng(7)
    x = np.arange(50.0)
    z = []
    for _ in range(1000):
        b, s, a = theil_sen(x, 3.0 + 0.02 * x + rng.standard_normal(50))
        z.append((b - 0.02) / s)
    inside = np.mean(np.abs(z) < 2.0)
    assert 0.92 <= inside <= 0.98           # 95.4 ± 0.7 % for a true σ (seed 7: 93.3 %)


def test_drift_threshold_false_alarm_rate_and_power():
    rng = np.random.default_rng(3)
    rate, n = 0.05, 80
    alarms = 0
    for _ in range(400):                   # no change: flagged at about the stated rate
        y = 10.0 + rng.standard_normal(n)
        alarms += drift_test(y, np.std(y, ddof=1), 20, 20, rate)["flagged"]
    assert 0.02 <= alarms / 400 <= 0.08
    y = 10.0 - 0.05 * np.arange(n) + rng.standard_normal(n)     # −3 σ over the 60 starts between
    assert drift_test(y, 1.0, 20, 20, 1e-3)["flagged"]
    assert drift_threshold(1.0, 20, 20, n, 0.05) == pytest.approx(1.99 * math.sqrt(0.1), rel=0.01)


def test_change_point_finds_a_step_and_not_a_drift():
    rng = np.random.default_rng(11)
    x, noise = np.arange(120.0), rng.standard_normal(120)
    step = step_test(x, 5.0 + 4.0 * (x >= 70) + noise, 1e-3)
    assert step["flagged"] and abs(step["index"] - 70) <= 1
    drift = step_test(x, 5.0 + 4.0 * x / 120 + noise, 1e-3)        # the same change, linear
    assert not drift["flagged"]
    assert not step_test(x, 5.0 + noise, 1e-3)["flagged"]


def _rows(vehicle, y, accepted=None):
    return [{"vehicle": vehicle, "source": f"{vehicle}/day{1 + i // 20:02d}.log", "t_start": float(i % 20),
             "params_accepted": True if accepted is None else accepted[i], "error": None,
             **{q: float(v) * (1 + j) for j, q in enumerate(trend.QUANTITIES)}} for i, v in enumerate(y)]


def test_vehicle_classification_on_synthetic_rows():
    rng = np.random.default_rng(5)
    n = 100
    base = 1500.0 + 15.0 * rng.standard_normal((3, n))
    x = np.arange(n)
    rows = (_rows("flat", base[0]) + _rows("worn", base[1] - 1.5 * x)
            + _rows("broken", base[2] - 400.0 * (x >= 55), accepted=[i % 10 != 3 for i in range(n)])
            + [{"vehicle": "broken", "source": "broken/day99.log", "error": "unreadable", "t_start": None}])
    result = trend.analyse(rows, TrendConfig())
    v = result["vehicles"]
    assert (v["flat"]["flag"], v["worn"]["flag"], v["broken"]["flag"]) == (None, "drift", "step")
    assert v["broken"]["step_at"] == 55 and v["broken"]["n_skipped"] == 10 and v["broken"]["n_starts"] == n
    assert v["broken"]["n_failed_logs"] == 1 and result["counts"]["skipped"] == 10
    worn = v["worn"]["slopes"]["keq"]          # keq is the third quantity: −1.5·3 per start
    assert abs(worn["per_1000_starts"] - -4500.0) < 3 * worn["sigma"]


def test_table_truth_slopes_fit_the_truth_column_as_the_estimate():
    """The resonance's truth: the trend's own fit of the table's truth column (rows without it
    skipped), so a truth that is the estimate plus a constant has the estimate's slope."""
    rng = np.random.default_rng(4)
    x = np.arange(60)
    rows = _rows("worn", 1500.0 + 15.0 * rng.standard_normal(60) - 3.0 * x)
    for r in rows:
        r["truth.resonance_frequency_hz"] = r["resonance_frequency_hz"] + 0.5
    rows[7]["truth.resonance_frequency_hz"] = None
    rows += _rows("no truth", 1500.0 + 15.0 * rng.standard_normal(60))
    slopes = generate.table_truth_slopes(rows)
    estimate = trend.analyse(rows)["vehicles"]["worn"]["slopes"]["resonance_frequency_hz"]["per_1000_starts"]
    assert slopes["worn"]["resonance_frequency_hz"] == pytest.approx(estimate, rel=0.02)
    assert slopes["worn"]["resonance_frequency_hz"] == pytest.approx(-6000.0, rel=0.05)   # 2nd quantity: −3·2 per start
    assert slopes["no truth"] == {}


def test_rows_as_a_table_reader_gives_them_back():
    """NaN for no error, numpy bools and floats (Parquet through pandas), "True" strings (CSV)."""
    rng = np.random.default_rng(9)
    x = np.arange(60)
    rows = _rows("worn", 1500.0 + 15.0 * rng.standard_normal(60) - 3.0 * x)
    as_read = [{**r, "error": float("nan"), "params_accepted": np.bool_(True) if i % 2 else "True",
                "keq": np.float64(r["keq"])} for i, r in enumerate(rows)]
    assert trend.analyse(as_read)["vehicles"]["worn"]["slopes"] == trend.analyse(rows)["vehicles"]["worn"]["slopes"]
    assert trend.analyse(as_read)["vehicles"]["worn"]["n_skipped"] == 0


def test_step_fit_slope_is_calibrated_with_the_step_taken_out():
    x = np.arange(60.0)
    z, sizes = [], []
    for seed in range(200):
        y = 5.0 + 0.01 * x - 3.0 * (x >= 25) + np.random.default_rng(100 + seed).standard_normal(60)
        b, sigma, a, c = trend.step_fit(x, y, 25)
        z.append((b - 0.01) / sigma)
        sizes.append(c)
    assert 0.9 <= np.mean(np.abs(z) < 2.0) <= 0.99
    assert abs(np.median(sizes) + 3.0) < 0.1


def test_long_lives_use_block_means_and_a_strided_scan(monkeypatch):
    monkeypatch.setattr(trend, "MAX_PAIRWISE_POINTS", 100)      # the limits as a 10,000-start life meets them
    monkeypatch.setattr(trend, "MAX_SPLITS", 50)
    rng = np.random.default_rng(2)
    x = np.arange(1000.0)
    b, sigma, _ = theil_sen(x, 0.002 * x + rng.standard_normal(1000))
    assert abs(b - 0.002) < 3 * sigma and sigma == pytest.approx(1 / math.sqrt(1000 ** 3 / 12), rel=0.3)
    step = step_test(x, 2.0 * (x >= 613) + rng.standard_normal(1000), 1e-3)
    assert step["flagged"] and abs(step["index"] - 613) <= 1
