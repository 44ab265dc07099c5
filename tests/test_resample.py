"""ecu.resample: senders on their own clocks, moved to one (pure functions, analytic signals)."""
import numpy as np
import pytest

from ecu.resample import fit_grid, hold_to_clock, to_clock

F = 14.0     # Hz, a drivetrain mode
W = 2 * np.pi * F


def angle(t):
    """A crank-like angle: a ramp plus a 14 Hz oscillation (rad)."""
    return 40.0 * t + 0.3 * np.sin(W * t)


def speed_mean(t_end, period):
    """The mean speed over (t_end − period, t_end]: what a tooth-count sensor reports."""
    return (angle(t_end) - angle(t_end - period)) / period


def torque(t):
    return 50.0 + 30.0 * np.cos(W * t + 0.4)


def torque_mean(t_end, period):
    prim = lambda t: 50.0 * t + 30.0 / W * np.sin(W * t + 0.4)
    return (prim(t_end) - prim(t_end - period)) / period


def stamps(instants, rng, latency=(0.15e-3, 2e-3)):
    """Log timestamps: each frame some latency after its sample instant."""
    return instants + rng.uniform(*latency, instants.size)


def test_a_motor_at_5_ms_is_moved_to_an_engine_at_10_ms_with_another_phase():
    rng = np.random.default_rng(1)
    t_eng = 0.0066 + 0.010 * np.arange(150)         # engine: 10 ms, phase 6.6 ms
    t_mot = 0.0021 + 0.005 * np.arange(300)         # motor: 5 ms, phase 2.1 ms
    g_eng, g_mot = fit_grid(stamps(t_eng, rng)), fit_grid(stamps(t_mot, rng))
    assert g_eng.period == pytest.approx(0.010, rel=1e-3) and g_mot.period == pytest.approx(0.005, rel=1e-3)
    target = g_eng.instants
    # the lower envelope of the stamps: sample instant + the shortest latency (≤ 0.3 ms here)
    assert np.all((target - t_eng > 0) & (target - t_eng < 0.35e-3))
    target = t_eng                                  # judge the interpolation on the true instants
    speed = to_clock(g_mot, speed_mean(t_mot, 0.005), "mean", target, 0.010)
    ok = np.isfinite(speed)
    assert ok.sum() >= 140
    # each grid's own phase error (≤ 0.35 ms) against the oscillation's 2300 rad/s²: ≤ 0.8 rad/s
    assert np.max(np.abs(speed[ok] - speed_mean(target[ok], 0.010))) < 0.8
    # the same latency for both senders: the relative phase is exact, so is the interpolation
    g_eng, g_mot = fit_grid(t_eng + 0.7e-3), fit_grid(t_mot + 0.7e-3)
    speed = to_clock(g_mot, speed_mean(t_mot, 0.005), "mean", g_eng.instants, 0.010)
    ok = np.isfinite(speed)
    assert np.max(np.abs(speed[ok] - speed_mean(t_eng[ok], 0.010))) < 0.02      # the last: the spline's end


def exact_grid(instants):
    g = fit_grid(instants + 1e-4)     # constant latency: the grid is the instants + 0.1 ms
    return g, g.instants


def test_mean_and_point_signals_on_exact_grids_are_exact_to_the_interpolation():
    t_mot = 0.0021 + 0.005 * np.arange(300)
    g, inst = exact_grid(t_mot)
    target = 0.0066 + 0.010 * np.arange(1, 148) + 1e-4
    speed = to_clock(g, speed_mean(inst, 0.005), "mean", target, 0.010)
    torq = to_clock(g, torque(inst), "point", target, 0.010)
    ok = np.isfinite(speed) & np.isfinite(torq)
    assert ok.sum() >= 145
    assert np.max(np.abs(speed[ok] - speed_mean(target[ok], 0.010))) < 2e-3       # rad/s
    assert np.max(np.abs(torq[ok] - torque_mean(target[ok], 0.010))) < 0.05       # N·m
    # a point torque taken as a mean would be half a period late: ~1 N·m/ms at 14 Hz
    wrong = to_clock(g, torque(inst), "mean", target, 0.010)
    assert np.max(np.abs(wrong[ok] - torque_mean(target[ok], 0.010))) > 1.0


def test_on_its_own_clock_a_mean_signal_is_unchanged():
    t = 0.003 + 0.010 * np.arange(100)
    g, inst = exact_grid(t)
    v = speed_mean(inst, 0.010)
    out = to_clock(g, v, "mean", inst, 0.010)
    assert np.allclose(out, v, rtol=1e-12, atol=1e-9)


def test_lost_frames_and_bad_values_are_lost_samples_not_guesses():
    t = 0.010 * np.arange(100)
    keep = np.ones(100, bool)
    keep[[40, 41]] = False                          # two frames lost on the bus
    g, inst = exact_grid(t[keep])
    assert list(np.diff(g.seq)).count(3) == 1      # counted across the hole
    v = speed_mean(inst, 0.010)
    v[70] = np.nan                                  # a value out of range, say
    target = g.t0 + g.period * np.arange(g.seq[-1] + 1)
    out = to_clock(g, v, "mean", target, 0.010)
    lost = ~np.isfinite(out)
    assert lost[40] and lost[41] and lost[g.seq[70]]
    assert lost.sum() <= 6
    assert np.allclose(out[~lost], speed_mean(target[~lost], 0.010), atol=1e-6)


def test_a_flag_is_held_and_goes_stale():
    g, inst = exact_grid(0.010 * np.arange(10))
    out = hold_to_clock(g, np.arange(10.0), inst[-1] + np.array([0.001, 0.02, 0.05]), max_age=0.03)
    assert out[0] == 9 and out[1] == 9 and np.isnan(out[2])


def test_bad_clocks_are_clear_errors():
    with pytest.raises(ValueError, match="two frames"):
        fit_grid([1.0])
    with pytest.raises(ValueError, match="do not advance"):
        fit_grid([1.0, 1.0, 1.0])
    g, inst = exact_grid(0.010 * np.arange(10))
    with pytest.raises(ValueError, match="kind"):
        to_clock(g, np.ones(10), "median", inst, 0.01)
