"""Parameter learning with lost samples, and the numerics it rests on (in-process, no bus)."""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from ecu.analysis import AnalysisConfig, _ice_from_peak, learn
from ecu.learning import LearningResult, lstsq, fit_engine_side, interval_kernel_mean, row_operator
from plant.model import reduce_to_2dof
from plant.params import PlantParams
from tools.paper import experiments as ex

PARAMS = ("keq", "inertia_isg", "inertia_ice")


@pytest.fixture(scope="module")
def first_start():
    """The default plant's first start, clean: (window, model it was analysed with, truth)."""
    params = PlantParams()
    report = ex.run_starts(params, starts=1)[0].report
    return report.window, report.model_before, reduce_to_2dof(params.drivetrain)


def with_bad_fills(window, lost_e, lost_i, rng, speed_sigma: float, torque_sigma: float):
    """The window with those samples marked lost and their values off by N(0, σ): the speeds
    (rad/s) of the lost channel, and the ISG torque (N·m) with the ISG channel."""
    noise = lambda sigma: sigma * rng.standard_normal(len(window.t))
    return dataclasses.replace(window, engine_speed=window.engine_speed + lost_e * noise(speed_sigma),
                               isg_speed=window.isg_speed + lost_i * noise(speed_sigma),
                               isg_torque=window.isg_torque + lost_i * noise(torque_sigma),
                               filled=lost_e | lost_i, filled_engine=lost_e, filled_isg=lost_i)


def corrupt(window, seed: int, fraction: float = 0.1):
    """A window where `fraction` of each channel's samples were lost and filled badly: speeds
    ±0.6 rad/s off (the ESKF fill's own error), the ISG torque ±10 N·m off."""
    rng = np.random.default_rng(seed)
    n = len(window.t)
    lost_e, lost_i = rng.random(n) < fraction, rng.random(n) < fraction
    return with_bad_fills(window, lost_e, lost_i, rng, 0.6, 10.0)


def errors(lr, truth) -> dict:
    return {k: 100 * abs(getattr(lr, k) / getattr(truth, k) - 1) for k in PARAMS}


def test_lost_samples_with_bad_fills_learn_about_as_well_as_clean(first_start):
    """10 % of each channel lost and filled 0.6 rad/s / 10 N·m off: the learning, which treats
    the fills' errors as unknowns, stays near the clean result; trusting the fills instead is
    several times worse (so the handling, not luck, does it).  Measured (8 seeds): mean |error|
    Keq 0.63 %, J_ISG 0.63 %, J_ICE 0.66 % (max 2.3 %) against 5.2 / 5.1 / 7.1 % trusting them;
    clean 0.45 / 0.05 / 0.37 %."""
    window, model, truth = first_start
    clean = errors(learn(window, model, AnalysisConfig()), truth)
    lossy, trusted = [], []
    for seed in range(8):
        w = corrupt(window, seed)
        lr = learn(w, model, AnalysisConfig())
        assert lr.accepted, lr.reason
        lossy.append(errors(lr, truth))
        none = np.zeros(len(w.t), bool)
        trusted.append(errors(learn(dataclasses.replace(w, filled=none, filled_engine=none, filled_isg=none),
                                    model, AnalysisConfig()), truth))
    mean = {k: float(np.mean([e[k] for e in lossy])) for k in PARAMS}
    worst = {k: float(np.max([e[k] for e in lossy])) for k in PARAMS}
    mean_trusted = {k: float(np.mean([e[k] for e in trusted])) for k in PARAMS}
    print("clean", clean, "lost, mean", mean, "max", worst, "fills trusted, mean", mean_trusted)
    assert all(mean[k] <= 1.0 and worst[k] <= 3.0 for k in PARAMS), (mean, worst)
    assert all(mean_trusted[k] >= 3 * mean[k] for k in PARAMS), (mean, mean_trusted)


def test_engine_side_estimates_lost_engine_speeds(first_start):
    """fit_engine_side's corrections of lost engine speeds: the fills were 0.6 rad/s off, the
    corrected speeds ≤ 0.1 rad/s rms (measured 0.066 for these six), with σ that cover the errors."""
    window, model, truth = first_start
    rng = np.random.default_rng(11)
    n = len(window.t)
    lost = np.zeros(n, bool)
    lost[rng.choice(np.arange(5, 40), 6, replace=False)] = True       # inside the unfired crank
    error = lost * 0.6 * rng.standard_normal(n)
    rpm = window.engine_speed * 60 / (2 * math.pi)
    rows = ~window.fired[1:-1] & (rpm[1:-1] > 30) & (rpm[1:-1] < 1000)
    rows = rows & np.r_[rows[1:], False] & np.r_[False, rows[:-1]]
    _, _, (correction, sigma) = fit_engine_side(window.ts, window.engine_speed + error, window.isg_speed,
                                                window.isg_torque, truth.inertia_isg, truth.gear_ratio, rows,
                                                lost_engine=lost)
    got = np.isfinite(sigma)
    assert got.sum() >= 5
    residual = (error + correction)[got]             # (estimate + δ̂) − truth
    rms = float(np.sqrt(np.mean(residual ** 2)))
    print("lost", int(lost.sum()), "estimated", int(got.sum()), "rms after", rms, "σ", sigma[got])
    assert rms <= 0.1
    assert np.all(np.abs(residual) <= 4 * sigma[got] + 0.02)


def test_interval_kernel_mean_is_the_triangle_average():
    """Interval means of cos(ωt) at 14.5 Hz, 100 Hz: the kernel rule is within 1 % of the exact
    triangle average sinc²(ωT/2)·cos(ωt_k), the boxcar ½(u[k] + u[k+1]) 6.5 % off."""
    ts, w = 0.01, 2 * math.pi * 14.5
    t = np.arange(0.0, 1.0, ts)
    means = (np.sin(w * t) - np.sin(w * (t - ts))) / (w * ts)
    exact = np.cos(w * t[1:-1]) * np.sinc(w * ts / 2 / math.pi) ** 2
    rule = interval_kernel_mean(means)
    assert np.max(np.abs(rule[:-1] - exact[:-1])) < 0.01
    assert np.max(np.abs(0.5 * (means[1:-1] + means[2:]) - exact)) > 0.06


def test_paired_rows_covariance_matches_monte_carlo():
    """Summing adjacent rows correlates their residuals (ρ = ½ for white noise): the sandwich
    covariance gives the spread a Monte Carlo shows (measured 0.92 of it), the plain one is
    ~30 % short (0.69)."""
    rng = np.random.default_rng(5)
    n = 60
    t = np.linspace(0.0, 1.0, n)
    x = np.column_stack([np.ones(n), t, np.sin(2 * math.pi * 1.5 * t)])
    rows = row_operator(np.ones(n, bool), pairs=True)
    xs = rows(x)
    estimates, sandwich, plain = [], [], []
    for _ in range(400):
        y = rows(rng.standard_normal(n))
        theta, cov, _ = lstsq(xs, y, rows.adjacent)
        _, cov_plain, _ = lstsq(xs, y)
        estimates.append(theta)
        sandwich.append(np.sqrt(np.diag(cov)))
        plain.append(np.sqrt(np.diag(cov_plain)))
    spread = np.std(estimates, axis=0)
    ratio_sandwich = np.mean(sandwich, axis=0) / spread
    ratio_plain = np.mean(plain, axis=0) / spread
    print("σ reported / σ Monte Carlo: sandwich", ratio_sandwich, "plain", ratio_plain)
    assert np.all(np.abs(ratio_sandwich - 1) < 0.15)
    assert ratio_plain[1] < 0.8


def test_resonance_route_for_j_ice_keeps_the_isg_sides_checks():
    """When the engine rows are too few, J_ICE comes from the resonance peak (eq. 26): the ISG
    side's set must still pass its own checks (a Keq known to ±300 % was accepted before), and
    J_ICE gets the σ the peak's distance from the natural frequency implies."""
    lr = LearningResult(False, "too few unfired samples", keq=11.0, gear_ratio=2.26, inertia_isg=0.104,
                        std_errors={"keq": 36.0, "gear_ratio": 0.98, "inertia_isg": 0.03}, condition=7.6e3,
                        ice_method="none")
    out = _ice_from_peak(lr, 14.5, AnalysisConfig())
    assert not out.accepted and out.reason
    good = dataclasses.replace(lr, keq=1586.0, gear_ratio=2.1, inertia_isg=0.0876,
                               std_errors={"keq": 8.0, "gear_ratio": 1e-4, "inertia_isg": 5e-4})
    # the peak is a ~5 % estimate of the natural frequency: J_ICE ±20 % here, so not used, and said
    out = _ice_from_peak(good, 14.5, AnalysisConfig())
    assert out.inertia_ice == pytest.approx(0.38, rel=0.05) and not out.accepted
    assert "inertia_ice too uncertain" in out.reason
    assert out.std_errors["inertia_ice"] / out.inertia_ice == pytest.approx(0.2, rel=0.15)


def test_heavy_random_loss_never_raises_and_what_is_accepted_is_within_its_sigma(first_start):
    """Up to 70 % of either channel lost (some as one gap of up to 14 samples), fills 2 rad/s and
    20 N·m off: the analysis never raises (a NaN damping estimate used to reach the eigen-solver)
    and never reports a σ from a fit with no degrees of freedom left (J_ICE ±1e-12 was accepted
    at 12 % off).  Measured, these 150 cases: 15 learned, the largest error 1 % + 0.56 × 3σ."""
    from ecu.analysis import analyse

    window, model, truth = first_start
    rng = np.random.default_rng(0)
    n = len(window.t)
    learned, worst = 0, 0.0
    for case in range(150):
        lost_e, lost_i = rng.random(n) < rng.uniform(0, 0.7), rng.random(n) < rng.uniform(0, 0.7)
        if case % 3 == 0:
            a = int(rng.integers(0, n - 15))
            b = a + int(rng.integers(1, 15))
            lost_e[a:b] = lost_i[a:b] = True
        w = with_bad_fills(window, lost_e, lost_i, rng, 2.0, 20.0)
        lr = analyse(w, model, AnalysisConfig()).learning
        if lr.accepted:
            learned += 1
            for k in PARAMS:
                sigma = lr.std_errors[k] / abs(getattr(lr, k))
                assert sigma > 1e-6, (case, k, lr.std_errors)
                ratio = (abs(getattr(lr, k) / getattr(truth, k) - 1) - 0.01) / (3 * sigma)
                worst = max(worst, ratio)
                assert ratio <= 1.0, (case, k, lr)
    print("learned", learned, "of 150; largest (error − 1 %)/3σ", round(worst, 2))
    assert learned >= 10


def test_a_numerical_failure_in_the_analysis_is_a_named_reason(first_start, monkeypatch):
    """Whatever the regressions hit on a degenerate window, the start ends with a reason and no
    numbers, and the caller (the ECU's tick) goes on."""
    import ecu.analysis as analysis

    window, model, _ = first_start

    def broken(*args, **kwargs):
        raise np.linalg.LinAlgError("SVD did not converge")

    monkeypatch.setattr(analysis, "learn", broken)
    out = analysis.analyse(window, model, AnalysisConfig())
    assert not out.learning.accepted and not out.resonance_found
    assert out.reasons == ("analysis failed: LinAlgError: SVD did not converge",)
    assert math.isnan(out.natural_frequency_hz)
