"""The accuracy report's verdicts and its account of each miss (tools.paper.report), on
synthetic sweep results: pure functions, no simulation."""
from __future__ import annotations

from tools.paper.report import SUMMARY, breakdown, gaps, summary_rows


def _rows(errors_by_mode: dict, key: str) -> list[dict]:
    return [{"f_eigen": f, key: e, "accepted": True} for f, errs in errors_by_mode.items() for e in errs]


def _results(**runs) -> dict:
    keys = {r for *_, r in SUMMARY}
    base = {r: [{"f_eigen": 14.53}] for r in keys}
    base.update(runs)
    return base


DEFAULT = {"learning": {"fixed_rmse": 1000.0, "learned_rmse": 3.0, "true_rmse": 3.0}}


def test_breakdown_names_the_drivetrains_beyond_the_max_and_the_rest():
    rows = _rows({9.75: [0.2, -13.0, 41.0], 14.53: [0.3, -0.4], 20.52: [0.9, 0.1]}, "resonance_vs_true_torque")
    text = breakdown({"noisy_200": rows}, "resonance_vs_true_torque", "noisy_200", 0.5, 1.0)
    assert "2 of 7 starts beyond 1.0 %, on the 9.75 Hz drivetrain (2, up to 41.00 %);" in text
    assert "the other drivetrains' mean / max 0.43 / 0.90 %" in text
    # the mean target: only the 9.75 Hz drivetrain's own mean exceeds 0.5 %
    assert "above 0.5 % on 1 of 3 drivetrains (9.75 Hz 18.07 %), the other 2: 0.43 %" in text


def test_breakdown_lists_the_worst_four_drivetrains_beyond_the_max():
    rows = _rows({10.0: [3.0], 11.0: [3.0, 4.0], 12.0: [2.5], 13.0: [5.0, 6.0, 7.0], 14.0: [2.2], 15.0: [0.5]},
                 "natural_vs_eigen")
    text = breakdown({"noisy_100": rows}, "natural_vs_eigen", "noisy_100", None, 2.0)
    assert text.startswith("8 of 9 starts beyond 2.0 %, on 5 of 6 drivetrains: the 13.00 Hz drivetrain "
                           "(3, up to 7.00 %), the 11.00 Hz drivetrain (2, up to 4.00 %), the 14.00 Hz")
    assert ", …; the other drivetrains' mean / max 0.50 / 0.50 %" in text


def test_breakdown_of_a_noisy_row_reports_each_half_of_the_noise():
    key = "inertia_isg"
    results = {"noisy_100": _rows({12.0: [1.0, -3.0], 20.0: [-6.0, 5.0]}, key),
               "disturbance_only_100": _rows({12.0: [2.0], 20.0: [4.0]}, key),
               "speed_noise_only_100": _rows({12.0: [0.5], 20.0: [-1.5]}, key)}
    text = breakdown(results, key, "noisy_100", 1.5, None)
    assert "above 1.5 % on 2 of 2 drivetrains (20.00 Hz 5.50 %, 12.00 Hz 2.00 %)" in text
    assert text.endswith("with the ISG disturbance alone 3.00 %, with the speed noise alone 1.00 %")


def test_gaps_lists_exactly_the_rows_not_met():
    results = _results(noisy_100=[{"f_eigen": 14.53, "inertia_isg": 2.4, "keq": 1.0, "natural_vs_eigen": 0.5,
                                   "rmse_pct_of_peak": 1.0, "gear_ratio": 0.01, "inertia_ice": 2.0,
                                   "resonance_vs_true_torque": 0.1}])
    verdicts = {r[0]: r[5] for r in summary_rows(results, DEFAULT)[1:]}
    assert verdicts["J_ISG, noisy"] == "**not met** (+0.90)"
    assert verdicts["Keq, noisy"] == "met"
    assert verdicts["RMSE after learning from 20 % off vs true params"] == "met"
    lines = gaps(results, DEFAULT)
    missed = [label for label, v in verdicts.items() if "not met" in v]
    assert len(lines) == len(missed) >= 1
    [jisg] = [line for line in lines if line.startswith("- **J_ISG, noisy**")]
    assert "not met (+0.90)" in jisg and "unmeasured ISG torque" in jisg
    assert "Measured: mean over its starts above 1.5 % on 1 of 1 drivetrains (14.53 Hz 2.40 %)" in jisg


def test_a_run_without_values_is_n_a_not_a_verdict():
    results = _results()
    verdicts = {r[0]: r[5] for r in summary_rows(results, DEFAULT)[1:]}
    assert verdicts["J_ISG, noisy"] == "n/a"
    assert breakdown(results, "inertia_isg", "noisy_100", 1.5, None) == ""
