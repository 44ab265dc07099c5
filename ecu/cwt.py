"""Continuous wavelet transform (analytic Morlet) for start-up resonance identification.

Definition (paper eq. (14)):  W(tau, s) = ∫ x(t) · (1/s) · psi*((t - tau)/s) dt,
computed for every scale at once in the frequency domain,
    W(tau, s) = IFFT[ X(omega) · psi_hat*(s·omega) ](tau),
with the analytic, L1-normalised Morlet wavelet
    psi_hat(s·omega) = 2 · exp(-(s·omega - omega0)^2 / 2) · [omega > 0].
The paper's eq. (15) wavelet is the non-analytic pi^(-1/4)·exp(i·omega0·x)·exp(-x^2/2);
we keep its Gaussian envelope and omega0 but drop the negative-frequency part and use the
1/s (L1) normalisation, so for x(t) = A·cos(2·pi·f·t) the magnitude at the matching scale
is |W| = A: the scalogram reads directly in the signal's units (N·m for damper torque).
Scale <-> frequency (peak-frequency convention): s = omega0 / (2·pi·f), s in seconds.
For a tone, log|W(s)| = log A - (s·omega - omega0)^2 / 2 is exactly quadratic in s; the
same holds for exp(-sigma·t)·cos(omega·t) away from the edges, which makes a 3-point
parabola in s an exact sub-bin peak estimator.
Frequency grid (paper, sect. 3.4): f_k = (fs/2) · 2^(-k/VPO), k = 0, 1, 2, ...
Cone of influence (COI): coefficient (f_k, t_n) is edge-free when the distance from t_n to
the nearer window edge is >= sqrt(2)·s_k (e-folding time of the Morlet, Torrence & Compo).
Discrete form: the filter bank is the DTFT of the *sampled* wavelet (psi_hat periodised with
2·pi·fs), so W equals the rectangle-rule discretisation of eq. (14),
W[n] = sum_m x[m]·(1/s)·psi*((m - n)/(fs·s))/fs, up to padding (exact with pad='zero').
Near Nyquist the wavelet's passband folds over: above ~0.75·fs/2 (omega0 = 6) the mirror
image of a tone leaks in and |W| ripples (about 1 % at 0.8·fs/2; beyond, the maximum moves
to the Nyquist bin and find_resonance reports no frequency); stay below for accuracy.
Only numpy is imported; everything is pure computation (no I/O).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

__all__ = ["MorletCwt", "Resonance", "cwt", "find_resonance", "frequency_grid",
           "scale_from_frequency", "frequency_from_scale", "scalogram"]

PADS = ("reflect", "symmetric", "zero")
DETRENDS = ("linear", "mean", None, "highpass")
_EFOLD = math.sqrt(2.0)   # COI e-folding time = sqrt(2)·s


def scale_from_frequency(f_hz, omega0=6.0):
    """Scale s [s] of the wavelet whose peak frequency is f_hz: s = omega0/(2·pi·f)."""
    return omega0 / (2.0 * np.pi * np.asarray(f_hz, dtype=float))


def frequency_from_scale(s, omega0=6.0):
    """Peak frequency [Hz] of scale s [s]: f = omega0/(2·pi·s)."""
    return omega0 / (2.0 * np.pi * np.asarray(s, dtype=float))


def _psi_hat(sw, omega0):
    """Analytic L1-normalised Morlet in the frequency domain: 2·exp(-(sw-omega0)^2/2)·[sw>0]."""
    return np.where(sw > 0, 2.0 * np.exp(-0.5 * (sw - omega0) ** 2), 0.0)


@lru_cache(maxsize=4)
def _filter_bank(fs, n_pad, scales_s, omega0):
    """psi_hat of each scale on the n_pad-point DFT circle, periodised with 2·pi·fs (MorletCwt).
    It depends on the window only through n_pad, so start windows of a few samples more or less
    share it: at 1 kHz it is 40 × 4096 exponentials, 5.5 ms of each post-start analysis."""
    omega = 2 * np.pi * np.fft.fftfreq(n_pad, 1.0 / fs)          # rad/s
    scales = np.array(scales_s)
    bank = sum(_psi_hat(scales[:, None] * (omega + 2 * np.pi * fs * m), omega0) for m in (0, 1))
    bank.setflags(write=False)
    return bank


def _check(fs, vpo, f_min, f_max, omega0, pad="reflect", detrend=None):
    """Raise ValueError for invalid arguments (all frequencies in Hz)."""
    fin = lambda v: v is not None and np.isfinite(v)  # noqa: E731
    for bad, msg in (
            (not (fin(fs) and fs > 0), f"fs must be a positive finite rate in Hz, got {fs!r}"),
            (not (fin(vpo) and vpo >= 1), f"voices_per_octave must be >= 1, got {vpo!r}"),
            (not (fin(omega0) and omega0 > 0), f"omega0 must be positive, got {omega0!r}"),
            (f_min is not None and not (fin(f_min) and f_min > 0), f"bad f_min {f_min!r}"),
            (f_max is not None and not (fin(f_max) and 0 < f_max <= fs / 2 * (1 + 1e-12)),
             f"f_max must be in (0, fs/2] Hz, got {f_max!r}"),
            (pad not in PADS, f"pad must be one of {PADS}, got {pad!r}"),
            (detrend not in DETRENDS, f"detrend must be one of {DETRENDS}, got {detrend!r}")):
        if bad:
            raise ValueError(msg)
    if f_min is not None and f_min >= (fs / 2 if f_max is None else f_max):
        raise ValueError(f"f_min ({f_min} Hz) must be below f_max / Nyquist")


def _grid(fs, vpo, f_min, f_max):
    """Paper grid restricted to [f_min, f_max]; may be empty (no validation)."""
    nyq = fs / 2.0
    k_lo = math.ceil(vpo * math.log2(nyq / f_max) - 1e-9)
    k_hi = math.floor(vpo * math.log2(nyq / f_min) + 1e-9) if f_min < nyq else k_lo - 1
    return nyq * 2.0 ** (-np.arange(max(k_lo, 0), k_hi + 1) / vpo)


def frequency_grid(fs, voices_per_octave, f_min, f_max=None):
    """Descending paper grid f_k = (fs/2)·2^(-k/VPO) [Hz] restricted to [f_min, f_max].

    f_max defaults to the Nyquist frequency fs/2 (k = 0)."""
    if f_min is None:
        raise ValueError("f_min is required")
    _check(fs, voices_per_octave, f_min, f_max, 6.0)
    return _grid(fs, voices_per_octave, f_min, fs / 2.0 if f_max is None else f_max)


class MorletCwt:
    """Precomputed (cached) analytic-Morlet filter bank for windows of n_samples at fs.

    Attributes: freqs_hz (descending, n_freqs), scales_s, efold_s (COI e-folding time sqrt(2)·s),
    n_pad (FFT length: next power of two >= 2·n_samples), coi_mask (n_freqs, n_samples; True =
    outside the edge-affected region), coi_freq_hz (n_samples; frequency below which W is
    edge-affected, inf at the edges). f_min=None selects the lowest frequency that has at
    least one coefficient inside the COI (its e-folding time sqrt(2)·s fits half the window).
    Padding: 'reflect' (x[1], x[0] | x[0], x[1] ...), 'symmetric' (edge sample repeated) or
    'zero'; the window sits in the middle of the padded buffer (at the start for 'zero')."""

    def __init__(self, fs, n_samples, voices_per_octave=15, f_min=None, f_max=None,
                 omega0=6.0, pad="reflect"):
        _check(fs, voices_per_octave, f_min, f_max, omega0, pad)
        n = int(n_samples)
        if n < 1:
            raise ValueError(f"n_samples must be >= 1, got {n_samples!r}")
        self.fs, self.n_samples, self.omega0, self.pad = float(fs), n, float(omega0), pad
        self.voices_per_octave = voices_per_octave
        f_max = fs / 2.0 if f_max is None else f_max
        if f_min is None:  # lowest frequency with any coefficient inside the COI
            d_max = ((n - 1) // 2) / fs
            f_min = _EFOLD * omega0 / (2 * np.pi * d_max) if d_max > 0 else np.inf
        self.freqs_hz = (_grid(fs, voices_per_octave, f_min, f_max) if f_min < f_max
                         else np.empty(0))
        self.scales_s = scale_from_frequency(self.freqs_hz, omega0)
        self.n_pad = max(2, 1 << math.ceil(math.log2(2 * n)))
        self._off = 0 if pad == "zero" else (self.n_pad - n) // 2
        if pad != "zero":  # index map of the padded buffer into the window
            period = 2 * n - 2 if (pad == "reflect" and n > 1) else 2 * n
            m = np.arange(-self._off, self.n_pad - self._off) % period
            self._idx = np.where(m >= n, period - m - (pad == "symmetric" or n == 1), m)
        # Filter bank on the full DFT circle: the DTFT of the *sampled* wavelet, i.e. psi_hat
        # periodised with 2·pi·fs (its tail above Nyquist folds onto negative bins). Then W is
        # exactly the discrete convolution of x with (1/s)·psi*(t/s)·dt, with no jump at Nyquist.
        self._bank = _filter_bank(self.fs, self.n_pad, tuple(self.scales_s.tolist()), self.omega0)
        d_s = np.minimum(np.arange(n), n - 1 - np.arange(n)) / fs       # distance to edge [s]
        self.efold_s = _EFOLD * self.scales_s                            # COI e-folding time
        self.coi_mask = d_s[None, :] >= self.efold_s[:, None]
        with np.errstate(divide="ignore"):
            self.coi_freq_hz = _EFOLD * omega0 / (2 * np.pi * d_s)
        self._tc = np.arange(n) - (n - 1) / 2.0
        self._tss = float(self._tc @ self._tc)
        for a in (self.freqs_hz, self.scales_s, self.efold_s, self._bank, self.coi_mask,
                  self.coi_freq_hz):
            a.setflags(write=False)                                      # shared via the cache

    @property
    def n_freqs(self):
        return self.freqs_hz.size

    def detrend(self, x, mode="linear"):
        """Remove the mean ('mean'), the least-squares line ('linear') or the slow part
        ('highpass': x minus x smoothed by a Gaussian of σ = 1/(2π·f_c), f_c = f_min/2, edges held)
        from x; None: copy.  'highpass' takes the quasi-static torque of a start (a ramp and
        plateau of ~200 N·m) out, which a line cannot: its edges would pose as a resonance."""
        x = np.asarray(x, dtype=float)
        if mode is None:
            return x.copy()
        if mode not in DETRENDS:
            raise ValueError(f"detrend must be one of {DETRENDS}, got {mode!r}")
        if mode == "highpass" and self.n_freqs:
            return x - gaussian_smooth(x, self.fs, 0.5 * float(self.freqs_hz.min()))
        y = x - x.mean()
        if mode == "linear" and self._tss > 0:
            y -= (self._tc @ y / self._tss) * self._tc
        return y

    def transform(self, x, detrend="linear"):
        """Complex CWT coefficients W [signal units], shape (n_freqs, n_samples)."""
        x = np.asarray(x, dtype=float)
        if x.shape != (self.n_samples,):
            raise ValueError(f"expected a 1-D window of {self.n_samples} samples, got {x.shape}")
        x = self.detrend(x, detrend) if detrend is not None else x
        xp = x if self.pad == "zero" else x[self._idx]
        w = np.fft.ifft(self._bank * np.fft.fft(xp, n=self.n_pad), axis=-1)
        return w[:, self._off:self._off + self.n_samples]


@lru_cache(maxsize=16)
def _bank(fs, n, vpo, f_min, f_max, omega0, pad):
    return MorletCwt(fs, n, vpo, f_min, f_max, omega0, pad)


def _cached(x, fs, vpo, f_min, f_max, omega0, pad):
    x = np.asarray(x, dtype=float)
    if x.ndim != 1:
        raise ValueError(f"x must be 1-D, got shape {x.shape}")
    _check(fs, vpo, f_min, f_max, omega0, pad)
    return x, _bank(float(fs), x.size, vpo, f_min, f_max, float(omega0), pad)


def cwt(x, fs, voices_per_octave=15, f_min=None, f_max=None, omega0=6.0, pad="reflect",
        detrend="linear"):
    """CWT of window x sampled at fs [Hz] -> (W complex (n_freqs, n), freqs_hz descending).

    Uses an lru-cached MorletCwt keyed on (fs, n, vpo, f_min, f_max, omega0, pad)."""
    x, bank = _cached(x, fs, voices_per_octave, f_min, f_max, omega0, pad)
    return bank.transform(x, detrend), bank.freqs_hz


def scalogram(x, fs, voices_per_octave=15, f_min=None, f_max=None, omega0=6.0,
              pad="reflect", detrend="linear"):
    """For plotting: (freqs_hz, |W| (n_freqs, n) in signal units, coi_freq_hz per sample)."""
    x, bank = _cached(x, fs, voices_per_octave, f_min, f_max, omega0, pad)
    return bank.freqs_hz, np.abs(bank.transform(x, detrend)), bank.coi_freq_hz


@dataclass(frozen=True)
class Resonance:
    """Resonance found in one window. Frequencies in Hz, amplitude in signal units.

    On failure frequency_hz and all derived values are nan and `reason` names the cause;
    peak_bin_hz is still reported for 'peak at the edge of the search range'."""
    frequency_hz: float
    amplitude: float
    time_s: float
    band_hz: tuple
    paper_frequency_hz: float
    paper_band_hz: tuple
    peak_bin_hz: float
    grid_hz: tuple
    reason: str | None = None

    @property
    def found(self):
        return self.reason is None


def _vertex(l3):
    """Offset d (samples, |d| <= 0.5) and log-gain of the parabola through 3 equispaced points."""
    curv = l3[0] - 2 * l3[1] + l3[2]
    if not curv < -1e-12:
        return 0.0, 0.0
    d = float(np.clip(0.5 * (l3[0] - l3[2]) / curv, -0.5, 0.5))
    return d, 0.5 * d * (l3[2] - l3[0]) + 0.5 * curv * d * d


def _vertex_2d(u3, l33):
    """Vertex (u, d, log-peak) of the quadratic l = c0 + c1·u + c2·d + c3·u² + c4·u·d + c5·d²
    fitted (least squares) to log|W| on the 3 × 3 cells around the peak: relative scales u3
    by sample offsets d = −1, 0, 1.  None where it has no maximum inside them (a stationary
    tone: flat in d, where the 1-D parabolas are exact).  The fit is the pseudo-inverse of the
    design (cached by u3: on the log-spaced grid every peak has the same relative scales)."""
    c = _quadratic_2d_pinv(*map(float, u3)) @ np.asarray(l33, float).ravel()
    h00, h01, h11 = 2.0 * c[3], c[4], 2.0 * c[5]
    det = h00 * h11 - h01 * h01
    if not (h00 < 0 and det > 1e-12 * abs(h00 * h11)):
        return None
    # the stationary point: H·[u, d] = −[c1, c2] (2 × 2, Cramer)
    u_pk = (-c[1] * h11 + c[2] * h01) / det
    d_pk = (-c[2] * h00 + c[1] * h01) / det
    if abs(d_pk) > 1.0:
        return None
    log_pk = c[0] + c[1] * u_pk + c[2] * d_pk + c[3] * u_pk * u_pk + c[4] * u_pk * d_pk + c[5] * d_pk * d_pk
    return float(u_pk), float(d_pk), float(log_pk)


@lru_cache(maxsize=64)
def _quadratic_2d_pinv(u0: float, u1: float, u2: float) -> np.ndarray:
    """Pseudo-inverse (6 × 9) of the design of _vertex_2d's quadratic on the cells u × d."""
    uu, dd = np.meshgrid(np.array([u0, u1, u2]), np.array([-1.0, 0.0, 1.0]), indexing="ij")
    uu, dd = uu.ravel(), dd.ravel()
    pinv = np.linalg.pinv(np.column_stack([np.ones_like(uu), uu, dd, uu * uu, uu * dd, dd * dd]))
    pinv.setflags(write=False)
    return pinv


def _parabola(u3, l3) -> tuple[float, float, float]:
    """(a2, a1, a0) of the parabola a2·u² + a1·u + a0 through 3 points (distinct u), from the
    divided differences (what np.polyfit(u3, l3, 2) solves by least squares, in closed form)."""
    u0, u1, u2 = map(float, u3)
    l0, l1, l2 = map(float, l3)
    d01, d12 = (l1 - l0) / (u1 - u0), (l2 - l1) / (u2 - u1)
    a2 = (d12 - d01) / (u2 - u0)
    a1 = d01 - a2 * (u0 + u1)
    return a2, a1, l0 - u0 * (a1 + a2 * u0)


def _crossing(u3, l3, level, i):
    """u where the parabola through (u3, l3) equals `level`, inside [u3[i], u3[i+1]]."""
    lo, hi = sorted((u3[i], u3[i + 1]))
    a2, a1, a0 = _parabola(u3, l3)
    c = a0 - level
    roots: tuple = ()
    if a2 != 0.0:
        disc = a1 * a1 - 4.0 * a2 * c
        if disc >= 0.0:
            # the stable pair: q = −(a1 + sign(a1)·√disc)/2, roots q/a2 and c/q
            q = -0.5 * (a1 + math.copysign(math.sqrt(disc), a1))
            roots = (q / a2, c / q) if q != 0.0 else (0.0,)
    elif a1 != 0.0:
        roots = (-c / a1,)
    inside = [r for r in roots if lo <= r <= hi]
    if inside:
        return float(inside[0])
    w = (level - l3[i]) / (l3[i + 1] - l3[i])             # linear fallback
    return float(u3[i] + w * (u3[i + 1] - u3[i]))


def gaussian_smooth(x, fs, f_corner):
    """x convolved with a unit-area Gaussian of σ = fs/(2π·f_corner) samples, edge-padded."""
    sigma = fs / (2 * math.pi * f_corner)
    half = int(4 * sigma) + 1
    kernel = np.exp(-0.5 * (np.arange(-half, half + 1) / sigma) ** 2)
    kernel /= kernel.sum()
    padded = np.pad(np.asarray(x, dtype=float), half, mode="edge")
    return np.convolve(padded, kernel, mode="same")[half:-half]


def find_resonance(x, fs, voices_per_octave=15, f_min=None, f_max=None, omega0=6.0,
                   coi=True, pad="zero", detrend="linear", excitation_hz=None,
                   excitation_tolerance=0.25):
    """Locate the resonance (max of |W| inside the COI) in one start-up window.

    excitation_hz (optional, one value per sample): the frequency of the main excitation
    order at each sample (2 × crank frequency for a four-cylinder engine).  The maximum is then
    searched only where |f/f_exc − 1| ≤ excitation_tolerance — where the excitation meets the
    mode (order tracking), so that the onset of cranking (a step, broadband) or the engine's
    later firing cannot pose as the resonance.  None: the paper's global maximum.

    frequency_hz, amplitude, time_s: the vertex of a quadratic in (s, t) fitted to log|W| on the
    3 × 3 cells around the peak (_vertex_2d); where it has none (a stationary tone) a 3-point
    parabola of log|W| vs scale s at the peak time (exact for a tone) and one in time;
    band_hz: half-power (-3 dB, |W| = peak/sqrt(2)) band of the |W| profile across frequency
    at the peak time, crossings found on a parabola in s through the 3 bins around each
    crossing (nan if the profile does not drop to -3 dB inside the COI/grid);
    paper_*: the paper's rule (midpoint of the peak bin and its larger neighbour).
    pad defaults to 'zero': reflect/symmetric padding can add up to ~8 % spurious amplitude
    at the COI boundary, which would attract the global maximum; zero padding only removes
    energy near the edges. Known biases (estimator = ridge maximum): Gaussian burst of width
    sd: f·(1 + ~1/(sd·2·pi·f)^2); free decay with an abrupt onset: +0.4...2 % (zeta 0.02-0.1),
    as the maximum sits where the wavelet straddles the onset."""
    _check(fs, voices_per_octave, f_min, f_max, omega0, pad, detrend)
    x = np.asarray(x, dtype=float)
    nan2 = (math.nan, math.nan)

    def fail(reason, grid=(), peak=math.nan):
        return Resonance(math.nan, math.nan, math.nan, nan2, math.nan, nan2, peak, grid, reason)

    if x.ndim != 1:
        raise ValueError(f"x must be 1-D, got shape {x.shape}")
    if x.size == 0:
        return fail("signal is empty")
    if not np.all(np.isfinite(x)):
        return fail("non-finite samples")
    x, bank = _cached(x, fs, voices_per_octave, f_min, f_max, omega0, pad)
    grid = tuple(bank.freqs_hz.tolist())
    xd = bank.detrend(x, detrend)
    peak_x = np.max(np.abs(x))
    if peak_x == 0 or np.max(np.abs(xd)) <= 1e-10 * peak_x:
        return fail("signal is flat", grid)
    if bank.n_freqs == 0 and f_min is not None:
        return fail("empty frequency grid (no bin between f_min and f_max)", grid)
    mask = bank.coi_mask if coi else np.ones(bank.coi_mask.shape, bool)
    rows = np.flatnonzero(mask.any(axis=1))
    if rows.size == 0:
        return fail("no coefficient inside the cone of influence", grid)
    mag = np.abs(bank.transform(xd, detrend=None))
    f, s = bank.freqs_hz, bank.scales_s
    search = mask
    if excitation_hz is not None:
        exc = np.asarray(excitation_hz, dtype=float)
        if exc.shape != x.shape:
            raise ValueError("excitation_hz must have one value per sample")
        with np.errstate(divide="ignore", invalid="ignore"):
            near = np.abs(f[:, None] / exc[None, :] - 1.0) <= excitation_tolerance
        search = mask & near
        if not search.any():
            return fail("the excitation never meets the search range inside the cone of influence", grid)
    k, n = np.unravel_index(np.argmax(np.where(search, mag, -1.0)), mag.shape)
    if k in (0, f.size - 1, rows[0], rows[-1]):
        return fail(f"peak at the edge of the search range ({f[k]:.4f} Hz)", grid, float(f[k]))
    if excitation_hz is not None and not (mag[k, n] >= mag[k - 1, n] and mag[k, n] >= mag[k + 1, n]):
        return fail("no resonance peak where the excitation passes (response rises towards the "
                    f"edge of the searched cells at {f[k]:.3f} Hz)", grid, float(f[k]))
    logm = np.log(np.maximum(mag[:, n], 1e-300))
    u = s / s[k] - 1.0                                   # relative scale, well conditioned
    a2, a1, a0 = _parabola(u[k - 1:k + 2], logm[k - 1:k + 2])
    u_pk = min(max(-a1 / (2 * a2), float(u[k - 1])), float(u[k + 1])) if a2 < 0 else 0.0   # (u ascends)
    log_pk = (a2 * u_pk + a1) * u_pk + a0
    dt, gain = (0.0, 0.0) if n in (0, x.size - 1) else _vertex(np.log(mag[k, n - 1:n + 2]))
    # the peak of |W| over the time-scale plane, not the scale parabola at the peak's sample: on a
    # ridge that drifts in frequency (a start's transient) the latter jumps with the sample grid
    joint = None if n in (0, x.size - 1) else \
        _vertex_2d(u[k - 1:k + 2], np.log(np.maximum(mag[k - 1:k + 2, n - 1:n + 2], 1e-300)))
    if joint is not None:
        u_pk, dt, log_joint = joint
        u_pk = float(np.clip(u_pk, u[k - 1], u[k + 1]))
        gain = log_joint - log_pk
    level, ok = log_pk - 0.5 * math.log(2.0), mask[:, n]
    edges = []
    for step in (-1, 1):                                 # -1: towards higher frequency
        j = k + step
        while 0 <= j < f.size and ok[j] and logm[j] >= level:
            j += step
        if not (0 <= j < f.size and ok[j]):
            edges.append(math.nan)
            continue
        sl = slice(j, j + 3) if step < 0 else slice(j - 2, j + 1)
        edges.append(s[k] * (1 + _crossing(u[sl], logm[sl], level, 0 if step < 0 else 1)))
    band = tuple(float(frequency_from_scale(e, omega0)) for e in edges[::-1])  # (lo, hi)
    nb = k - 1 if mag[k - 1, n] >= mag[k + 1, n] else k + 1
    return Resonance(
        frequency_hz=float(frequency_from_scale(s[k] * (1 + u_pk), omega0)),
        amplitude=math.exp(log_pk + gain), time_s=float((n + dt) / bank.fs), band_hz=band,
        paper_frequency_hz=0.5 * float(f[k] + f[nb]),
        paper_band_hz=tuple(sorted((float(f[k]), float(f[nb])))),
        peak_bin_hz=float(f[k]), grid_hz=grid, reason=None)
