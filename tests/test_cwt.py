"""Tests for ecu.cwt (analytic-Morlet CWT, resonance finder). Fast and deterministic."""
import dataclasses
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from ecu.cwt import (MorletCwt, Resonance, cwt, find_resonance, frequency_from_scale,
                     frequency_grid, scale_from_frequency, scalogram)

A = 37.5          # N·m
F_N = 14.53       # Hz, paper's natural frequency


def tone(f, fs, dur, amp=A, phase=0.3, offset=0.0, slope=0.0):
    t = np.arange(int(round(dur * fs))) / fs
    return amp * np.cos(2 * np.pi * f * t + phase) + offset + slope * t


def psi_time(t, omega0=6.0):
    """Exact time-domain analytic Morlet: inverse FT of 2·exp(-(w-w0)^2/2)·[w>0]."""
    from scipy.special import wofz
    return np.exp(-omega0 ** 2 / 2) / np.sqrt(2 * np.pi) * wofz((t - 1j * omega0) / np.sqrt(2))


# --- frequency grid (paper sect. 3.4) -------------------------------------------------------

def test_grid_reproduces_paper_bins():
    g = frequency_grid(50, 15, 1.0)
    assert g[0] == pytest.approx(25.0) and np.all(np.diff(g) < 0)
    assert g[11] == pytest.approx(15.0378, abs=1e-4)
    assert g[12] == pytest.approx(14.3587, abs=1e-4)
    g45 = frequency_grid(50, 45, 1.0)
    assert g45[35] == pytest.approx(14.5816, abs=1e-4)
    assert g45[36] == pytest.approx(14.3587, abs=1e-4)
    r = frequency_grid(50, 15, 10.0, 20.0)
    assert r.min() >= 10.0 and r.max() <= 20.0
    assert np.allclose(r, g[(g >= 10) & (g <= 20)])


def test_scale_frequency_convention():
    assert scale_from_frequency(F_N) == pytest.approx(6.0 / (2 * np.pi * F_N))
    assert frequency_from_scale(scale_from_frequency(F_N, 7.0), 7.0) == pytest.approx(F_N)


# --- paper's midpoint rule --------------------------------------------------------------------

def test_paper_rule_gives_14_698_at_fs50_vpo15():
    r = find_resonance(tone(F_N, 50, 1.0), 50, 15)
    assert r.found
    assert r.paper_frequency_hz == pytest.approx(14.698, abs=1e-3)
    assert r.paper_band_hz == pytest.approx((14.3587, 15.0378), abs=1e-4)
    assert r.peak_bin_hz == pytest.approx(14.3587, abs=1e-4)
    # our refined estimate is much closer to the true 14.53 Hz than the paper's 1.1 %
    assert abs(r.frequency_hz / F_N - 1) < 5e-4


@pytest.mark.parametrize("f", [14.38, 14.45, 14.60, 14.69, 14.80, 14.95, 15.02])
def test_paper_rule_any_tone_between_the_bins(f):
    assert find_resonance(tone(f, 50, 1.0), 50).paper_frequency_hz == pytest.approx(14.698,
                                                                                   abs=1e-3)


def test_paper_band_at_vpo45():
    r = find_resonance(tone(F_N, 50, 1.0), 50, 45)
    assert r.paper_band_hz == pytest.approx((14.3587, 14.5816), abs=1e-4)


# --- steady tones: refined frequency and amplitude -------------------------------------------

TONES = [(fs, dur, f) for fs, dur in [(50, 1.0), (100, 2.0), (200, 2.0)]
         for f in [9.2, 10.7, 12.3, F_N, 16.1, 17.5, 19.4, 22.0]
         if f <= 0.7 * fs / 2]   # above ~0.75·Nyquist the passband folds over (see below)


@pytest.mark.parametrize("fs,dur,f", TONES)
@pytest.mark.parametrize("phase", [0.0, 1.1, 2.5])
def test_steady_tone(fs, dur, f, phase):
    r = find_resonance(tone(f, fs, dur, phase=phase, offset=420.0, slope=-35.0), fs)
    assert r.found, r.reason
    assert abs(r.frequency_hz / f - 1) < 5e-4
    assert abs(r.amplitude / A - 1) < 1e-2
    assert 0.0 <= r.time_s <= dur
    # half-power band of the Morlet response: s·w = w0 ± sqrt(ln 2)
    lo, hi = f * 6 / (6 + math.sqrt(math.log(2))), f * 6 / (6 - math.sqrt(math.log(2)))
    assert r.band_hz == pytest.approx((lo, hi), rel=5e-3)
    assert r.band_hz[0] < r.frequency_hz < r.band_hz[1]
    assert r.paper_band_hz[0] <= r.paper_frequency_hz <= r.paper_band_hz[1]


@pytest.mark.parametrize("f,tol", [(18.5, 5e-4), (19.4, 5e-3), (20.0, 2e-2), (22.0, None)])
def test_near_nyquist_degrades_gracefully(f, tol):
    """fs = 50 Hz: accurate to ~0.74·Nyquist, then aliasing of the wavelet's upper tail;
    above ~0.8·Nyquist the maximum moves to the Nyquist bin and no frequency is reported."""
    r = find_resonance(tone(f, 50, 1.0), 50)
    if tol is None:
        assert math.isnan(r.frequency_hz) and "edge of the search range (25.0000 Hz)" in r.reason
    else:
        assert abs(r.frequency_hz / f - 1) < tol


@settings(max_examples=40, derandomize=True, deadline=None, database=None)
@given(f=st.floats(9.0, 17.0), phase=st.floats(0, 2 * np.pi), amp=st.floats(1.0, 500.0))
def test_steady_tone_property(f, phase, amp):
    r = find_resonance(tone(f, 50, 1.0, amp=amp, phase=phase, offset=3 * amp), 50)
    assert abs(r.frequency_hz / f - 1) < 5e-4 and abs(r.amplitude / amp - 1) < 1e-2


def test_magnitude_equals_amplitude_at_matching_scale():
    fs, n = 100, 400
    bank = MorletCwt(fs, n, 15, f_min=5.0)
    k = int(np.argmin(abs(bank.freqs_hz - F_N)))
    x = tone(bank.freqs_hz[k], fs, n / fs)
    mag = np.abs(bank.transform(x))[k]
    assert np.allclose(mag[150:250], A, rtol=1e-6)


# --- transients ------------------------------------------------------------------------------

@pytest.mark.parametrize("fs,dur", [(50, 1.0), (100, 2.0), (200, 2.0)])
@pytest.mark.parametrize("f,sd", [(11.0, 0.15), (F_N, 0.1), (F_N, 0.25), (17.0, 0.2)])
def test_gaussian_burst(fs, dur, f, sd):
    """Burst a·exp(-(t-t0)^2/(2·sd^2))·cos(w·t): the continuous ridge maximum at t0 is
    |W(s)| = a·sd/sqrt(sd^2+s^2)·exp(-sd^2·(s·w-w0)^2/(2·(sd^2+s^2))), slightly above f
    (by ≈ 1/(sd·w)^2). Stated tolerance: 1e-3 against that exact value, 2/(sd·w)^2 vs f."""
    t = np.arange(int(dur * fs)) / fs
    x = 25.0 * np.exp(-0.5 * ((t - dur / 2) / sd) ** 2) * np.cos(2 * np.pi * f * t) + 3 * t
    r = find_resonance(x, fs)
    w, a = 2 * np.pi * f, sd ** 2
    s = np.linspace(0.8, 1.2, 400001) * 6.0 / w
    m = 25.0 * sd / np.sqrt(a + s * s) * np.exp(-a * (s * w - 6.0) ** 2 / (2 * (a + s * s)))
    assert r.frequency_hz == pytest.approx(6.0 / (2 * np.pi * s[np.argmax(m)]), rel=1e-3)
    assert r.amplitude == pytest.approx(m.max(), rel=1e-3)
    assert r.time_s == pytest.approx(dur / 2, abs=0.5 / fs)
    assert 0 < r.frequency_hz / f - 1 < 2 / (sd * w) ** 2


@pytest.mark.parametrize("fs", [100, 200, 500])
def test_chirp_burst_peak_does_not_depend_on_the_sample_grid(fs):
    """A burst whose frequency drifts (14 Hz + 8 Hz/s, as a start's transient does) delayed by
    fractions of a sample: the peak of |W| over the time-scale plane is the same signal
    feature, so its frequency must not move.  Read at the peak's sample (the scale parabola
    alone) it moved by 0.32 % at 100 Hz, jumping back as the peak crossed to the next sample;
    the 3 × 3 vertex: 0.001 %."""
    def burst(delay):
        t = np.arange(int(1.2 * fs)) / fs - delay / fs
        return np.exp(-0.5 * ((t - 0.6) / 0.12) ** 2) * np.sin(2 * np.pi * (14 * t + 4 * t * t))
    f = [find_resonance(burst(d), fs, 15, f_min=5.0, f_max=0.74 * fs / 2, detrend="linear").frequency_hz
         for d in np.linspace(0.0, 1.0, 11)]
    assert max(f) - min(f) < 2e-4 * np.mean(f)
    # the ridge at the envelope's peak: 14 + 8·0.6 = 18.8 Hz, plus the burst's 1/(sd·w)² bias
    assert np.mean(f) == pytest.approx(18.8 * (1 + 1 / (0.12 * 2 * np.pi * 18.8) ** 2), rel=2e-3)


@pytest.mark.parametrize("fs,dur", [(50, 1.0), (100, 1.0), (200, 2.0)])
@pytest.mark.parametrize("zeta,tol", [(0.02, 0.01), (0.05, 0.025)])
def test_decaying_sinusoid(fs, dur, zeta, tol):
    """Free decay starting at t=0. The global maximum sits just inside the COI, where the
    wavelet straddles the onset, which biases the estimate upward (measured +0.4...1.5 %).
    Stated tolerance vs the damped frequency: 1 % (zeta=0.02), 2.5 % (zeta=0.05)."""
    t = np.arange(int(dur * fs)) / fs
    wn = 2 * np.pi * F_N
    wd = wn * math.sqrt(1 - zeta ** 2)
    x = 30 * np.exp(-zeta * wn * t) * np.sin(wd * t) + 200 + 20 * t
    r = find_resonance(x, fs)
    assert r.found and abs(r.frequency_hz / (wd / 2 / np.pi) - 1) < tol
    assert r.time_s < 0.3


# --- detrending ------------------------------------------------------------------------------

def test_linear_detrend_removes_quasi_static_torque():
    x = tone(F_N, 50, 1.0, phase=0.4, offset=800.0, slope=300.0)
    r = find_resonance(x, 50)                       # default detrend='linear'
    assert abs(r.frequency_hz / F_N - 1) < 5e-4 and abs(r.amplitude / A - 1) < 1e-2
    assert abs(find_resonance(x, 50, detrend="mean").frequency_hz / F_N - 1) > 1e-2
    assert abs(find_resonance(x, 50, detrend=None).frequency_hz / F_N - 1) > 1e-2
    r_mean = find_resonance(tone(F_N, 50, 1.0, offset=800.0), 50, detrend="mean")
    assert abs(r_mean.frequency_hz / F_N - 1) < 5e-4


def test_transform_detrend_modes():
    bank = MorletCwt(50, 50)
    x = tone(F_N, 50, 1.0, offset=50.0, slope=10.0)
    assert np.allclose(bank.detrend(x, "mean").mean(), 0, atol=1e-12)
    y = bank.detrend(x, "linear")
    assert abs(np.polyfit(np.arange(50), y, 1)[0]) < 1e-12
    assert np.array_equal(bank.transform(x), bank.transform(y, detrend=None))


# --- failure modes and argument validation ---------------------------------------------------

@pytest.mark.parametrize("x,reason", [
    (np.array([]), "signal is empty"),
    (np.zeros(50), "signal is flat"),
    (np.full(50, 123.0), "signal is flat"),
    (5.0 + 2.0 * np.arange(50), "signal is flat"),
    (np.r_[tone(F_N, 50, 1.0)[:-1], np.nan], "non-finite samples"),
    (np.r_[np.inf, tone(F_N, 50, 1.0)[1:]], "non-finite samples"),
    (np.random.default_rng(0).standard_normal(5), "no coefficient inside the cone of influence"),
    (np.array([1.0]), "signal is flat"),
])
def test_no_valid_peak_gives_nan_and_reason(x, reason):
    r = find_resonance(x, 50)
    assert isinstance(r, Resonance) and not r.found
    assert r.reason == reason and math.isnan(r.frequency_hz) and math.isnan(r.amplitude)
    assert all(math.isnan(v) for v in (*r.band_hz, r.paper_frequency_hz, *r.paper_band_hz))


def test_short_window_with_explicit_range_outside_coi():
    x = np.random.default_rng(1).standard_normal(12)
    r = find_resonance(x, 50, f_min=2.0, f_max=10.0)
    assert r.reason == "no coefficient inside the cone of influence"
    assert math.isnan(r.frequency_hz) and len(r.grid_hz) > 0


@pytest.mark.parametrize("f,kw,edge", [(23.0, dict(f_max=20.0), 19.8425),
                                       (3.0, dict(f_min=5.0), 5.1952)])
def test_peak_at_edge_of_range_is_not_a_resonance(f, kw, edge):
    r = find_resonance(tone(f, 50, 2.0), 50, **kw)
    assert math.isnan(r.frequency_hz)
    assert r.reason.startswith("peak at the edge of the search range")
    assert f"{edge:.4f} Hz" in r.reason and r.peak_bin_hz == pytest.approx(edge, abs=1e-4)


@pytest.mark.parametrize("kw", [dict(fs=0), dict(fs=-50), dict(fs=np.nan),
                                dict(voices_per_octave=0), dict(voices_per_octave=0.5),
                                dict(f_min=20.0, f_max=10.0), dict(f_min=12.0, f_max=12.0),
                                dict(f_min=-1.0), dict(f_min=30.0), dict(f_max=26.0),
                                dict(omega0=0.0), dict(pad="periodic"), dict(detrend="cubic")])
def test_invalid_arguments_raise(kw):
    args = dict(fs=50, voices_per_octave=15) | kw
    x = tone(F_N, 50, 1.0)
    with pytest.raises(ValueError):
        find_resonance(x, **args)
    if "detrend" not in kw:
        with pytest.raises(ValueError):
            cwt(x, **args)


def test_invalid_arguments_raise_elsewhere():
    for bad in (lambda: frequency_grid(0, 15, 1.0), lambda: frequency_grid(50, 0, 1.0),
                lambda: frequency_grid(50, 15, 20.0, 10.0), lambda: MorletCwt(50, 0),
                lambda: MorletCwt(50, 50).transform(np.zeros(49)),
                lambda: find_resonance(np.zeros((2, 50)), 50),
                lambda: cwt(np.zeros((2, 50)), 50)):
        with pytest.raises(ValueError):
            bad()


# --- transform: cache, normalisation vs direct convolution, COI -----------------------------

def test_cached_class_matches_function():
    x = tone(F_N, 50, 1.0, offset=100.0) + np.random.default_rng(2).standard_normal(50)
    w_fn, f_fn = cwt(x, 50)
    w_cls = MorletCwt(50, 50).transform(x)
    assert np.array_equal(w_fn, w_cls) and w_fn.shape == (f_fn.size, 50)
    assert np.array_equal(cwt(x, 50)[0], w_fn)
    r1, r2 = find_resonance(x, 50), find_resonance(x, 50)
    assert r1 == r2
    with pytest.raises(dataclasses.FrozenInstanceError):
        r1.frequency_hz = 1.0


@pytest.mark.parametrize("fs,n", [(50, 50), (100, 200), (1000, 1000)])
@pytest.mark.parametrize("omega0,tol", [(6.0, 5e-9), (8.0, 1e-12)])
def test_matches_direct_time_domain_convolution(fs, n, omega0, tol):
    """W[n] = sum_m x[m]·(1/s)·psi*((t_m-t_n)/s)·dt with the exact analytic wavelet.
    With omega0=6 the analytic cut at w=0 is a jump of 2·exp(-18) ≈ 3e-8 whose slow tail
    is wrapped differently by the circular FFT: agreement ~1e-9; with omega0=8 it is exact."""
    x = np.random.default_rng(3).standard_normal(n)
    t = np.arange(n) / fs
    for pad in ("zero", "reflect"):
        bank = MorletCwt(fs, n, 15, omega0=omega0, pad=pad)
        w = bank.transform(x, detrend=None)
        for k in (0, bank.n_freqs // 3, bank.n_freqs // 2):
            s = bank.scales_s[k]
            d = np.array([np.sum(x * np.conj(psi_time((t - tau) / s, omega0))) / (s * fs)
                          for tau in t])
            inner = np.full(n, True) if pad == "zero" else (t >= 7 * s) & (t <= t[-1] - 7 * s)
            if not inner.any():
                continue
            err = np.abs(w[k] - d)[inner].max() / np.abs(d).max()
            assert err < (tol if pad == "zero" else max(tol, 1e-9) * 10), (pad, k, err)


def test_cone_of_influence():
    fs, n = 50, 50
    freqs, mag, coi_f = scalogram(tone(F_N, fs, 1.0), fs)
    bank = MorletCwt(fs, n)
    assert mag.shape == (freqs.size, n) and coi_f.shape == (n,) and np.all(mag >= 0)
    assert np.isinf(coi_f[0]) and np.isinf(coi_f[-1])
    assert not bank.coi_mask[:, 0].any() and not bank.coi_mask[:, -1].any()
    assert bank.coi_mask[:, n // 2].all()         # default f_min: lowest bin fits the centre
    d = np.minimum(np.arange(n), n - 1 - np.arange(n)) / fs
    assert np.array_equal(bank.coi_mask, d[None, :] >= np.sqrt(2) * bank.scales_s[:, None])
    assert np.allclose(bank.efold_s, np.sqrt(2) * 6 / (2 * np.pi * bank.freqs_hz))
    inside = freqs[:, None] >= coi_f[None, :] * (1 + 1e-12)
    assert np.array_equal(inside, bank.coi_mask & inside)
    assert freqs.min() >= np.sqrt(2) * 6 / (2 * np.pi * (24 / fs))


def test_agrees_with_pywavelets_peak_bin():
    pywt = pytest.importorskip("pywt")
    c = 6.0 / (2 * np.pi)
    wav = pywt.ContinuousWavelet(f"cmor2.0-{c}")     # exp(-t^2/2)·exp(i·6·t)
    for fs, dur in ((50, 1.0), (100, 2.0)):
        for f in (9.3, 12.0, F_N, 16.0):
            x = tone(f, fs, dur)
            bank = MorletCwt(fs, x.size, pad="zero")
            scales = c * fs / bank.freqs_hz            # pywt scale in samples
            coef, _ = pywt.cwt(x, scales, wav, sampling_period=1 / fs)
            k = int(np.argmax(np.abs(coef[:, x.size // 2]) / np.sqrt(scales)))  # L2 -> L1
            r = find_resonance(x, fs)
            assert abs(math.log2(bank.freqs_hz[k] / r.peak_bin_hz)) <= 1 / 15 + 1e-9


def test_module_does_not_import_scipy():
    code = "import sys, ecu.cwt; assert not any(m.startswith('scipy') for m in sys.modules)"
    root = Path(__file__).resolve().parents[1]
    subprocess.run([sys.executable, "-c", code], check=True, cwd=root)


def test_cwt_input_decimates_fast_inputs_and_keeps_the_peak():
    """ecu.analysis.cwt_input: 1 kHz -> 200 Hz (q = 5), 2 kHz -> 200 Hz, 100 / 200 Hz as they
    are; a decaying 14.5 Hz tone's resonance from the decimated samples matches the 1 kHz one."""
    from ecu.analysis import cwt_input
    rng = np.random.default_rng(3)
    for fs, q in ((100.0, 1), (200.0, 1), (333.0, 1), (500.0, 2), (1000.0, 5), (2000.0, 10)):
        x = rng.standard_normal(int(1.2 * fs))
        exc = np.linspace(0.0, 40.0, x.size)
        y, e, fs_out = cwt_input(x, exc, fs, 200.0)
        assert fs_out == fs / q and len(y) == -(-x.size // q) and len(e) == len(y)
        assert np.array_equal(e, exc[::q][:len(y)])
        if q == 1:
            assert y is x
    fs = 1000.0
    t = np.arange(int(1.2 * fs)) / fs
    tone = np.where(t > 0.2, np.exp(-2 * np.pi * 14.5 * 0.05 * (t - 0.2)) * np.sin(2 * np.pi * 14.5 * (t - 0.2)), 0.0)
    full = find_resonance(tone, fs, f_min=5.0, f_max=30.0)
    y, _, fs_out = cwt_input(tone, None, fs, 200.0)
    dec = find_resonance(y, fs_out, f_min=5.0, f_max=30.0)
    assert dec.frequency_hz == pytest.approx(full.frequency_hz, rel=2e-3)
    assert dec.amplitude == pytest.approx(full.amplitude, rel=1e-2)


def test_decimate_fir_is_scipy_decimate_without_importing_it():
    """ecu.analysis.decimate_fir equals scipy.signal.decimate(x, q, ftype="fir", zero_phase=True)
    to rounding, for even and odd lengths; and the live ECU's 1 kHz analysis path (cwt_input)
    leaves scipy.signal unimported (its import alone took 0.5-1.4 s, inside a tick)."""
    from scipy.signal import decimate

    from ecu.analysis import decimate_fir
    rng = np.random.default_rng(5)
    for q in (2, 3, 5, 10):
        for n in (8 * q, 1200, 1201, 1999):
            x = np.cumsum(rng.standard_normal(n))
            ref = decimate(x, q, ftype="fir", zero_phase=True)
            got = decimate_fir(x, q)
            assert got.shape == ref.shape
            assert np.max(np.abs(got - ref)) <= 1e-12 * np.max(np.abs(ref))
    code = ("import sys, numpy as np; from ecu.analysis import cwt_input; "
            "cwt_input(np.sin(np.arange(1200) / 9.0), None, 1000.0, 200.0); "
            "assert 'scipy.signal' not in sys.modules, 'scipy.signal imported'")
    subprocess.run([sys.executable, "-c", code], check=True, cwd=Path(__file__).resolve().parents[1])
