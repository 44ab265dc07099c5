"""Per-start views of tools.analyze: the windows, the table, the truth comparison, the figures.

A start window is the ``ecu.analysis.Window`` that EcuPipeline analysed, carried by its
``StartReport.window``: t, ω_ICE, ω_ISG (rad/s), T_ISG, T̂_damper, T̂_spring (N·m), filled, …
at the uniform interval ``ts``.  matplotlib is imported only here, lazily, with the Agg backend.
"""
from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np

from ecu import cwt
from ecu.pipeline import EcuPipeline

RPM_PER_RAD_S = 60.0 / (2.0 * math.pi)


class Recorder(EcuPipeline):
    """EcuPipeline that also keeps what the inputs did (for tools.analyze's "why no start"):
    samples, armed (the detector ever left "unarmed"), rpm ([min, max] engine speed), torque
    (max |T_ISG|, N·m)."""

    def __post_init__(self):
        super().__post_init__()
        self.samples, self.armed, self.torque = 0, False, 0.0
        self._speed_range = [math.inf, -math.inf]       # rad/s (NaN, a lost speed, never enters)

    @property
    def rpm(self) -> list[float]:
        return [w * 60 / (2 * math.pi) for w in self._speed_range]

    def feed(self, sample):
        events = super().feed(sample)
        self.samples += 1
        w, span = sample.engine_speed, self._speed_range
        if w < span[0]:
            span[0] = w
        if w > span[1]:
            span[1] = w
        torque = abs(sample.isg_torque)
        if torque > self.torque:
            self.torque = torque
        if not self.armed and self.detector.phase != "unarmed":
            self.armed = True
        return events


def _num(v):
    return None if v is None or not math.isfinite(v) else float(v)


def _resonance(x, fs, config):
    f_max = min(config.f_max_hz, 0.74 * fs / 2)
    return cwt.find_resonance(x, fs, config.voices_per_octave, f_min=config.f_min_hz, f_max=f_max,
                              detrend=config.detrend)


def aligned_truth(window, ts, values):
    """True torque at each window sample: the latest finite value stamped at or before the
    sample (NaN where there is none within 3 cycles)."""
    from ecu.resample import latest_at
    good = np.isfinite(values)
    return latest_at(ts[good], values[good], window.t, 3 * window.ts + 1e-9)


def truth_of(window, true, config) -> dict | None:
    """Damper-torque RMSE of the estimate against the aligned truth over the window (samples not
    interpolated), and the true torque's resonance with the ECU's CWT settings."""
    use = np.isfinite(true) & ~np.asarray(window.filled, bool)
    if not use.any():
        return None
    err = window.damper_torque[use] - true[use]
    out = {"damper_torque_rmse_nm": float(np.sqrt(np.mean(err ** 2))),
           "peak_damper_torque_nm": float(np.max(np.abs(true[use]))), "samples": int(use.sum())}
    if np.isfinite(true).all():
        res = _resonance(true, 1.0 / window.ts, config)
        out.update(resonance_frequency_hz=_num(res.frequency_hz), resonance_amplitude_nm=_num(res.amplitude),
                   band_hz=[_num(res.band_hz[0]), _num(res.band_hz[1])], resonance_reason=res.reason)
    return out


def require_matplotlib():
    from dbc.errors import UsageError
    try:
        import matplotlib
    except ImportError:
        raise UsageError("matplotlib is not installed: pip install matplotlib") from None
    matplotlib.use("Agg")


def plot_path(path: str, start_id: int, several: bool) -> Path:
    p = Path(path)
    return p.with_name(f"{p.stem}-start{start_id}{p.suffix}") if several else p


def plot_starts(path: str, starts, config) -> list[Path]:
    """One PNG per tools.analyze.StartResult in ``starts`` (``config``: the pipeline's
    AnalysisConfig); returns the paths."""
    out = []
    for s in starts:
        p = plot_path(path, s.start_id, len(starts) > 1)
        plot_start(p, s.report, config, s.true_torque, s.source)
        out.append(p)
    return out


def figure_title(report, source: str = "") -> str:
    """'start N · SOURCE · when': the start's time as UTC when the log's timestamps are epoch
    seconds (candump -L, python-can's loggers on a live bus), else as seconds of the log."""
    t = report.t_start
    if t > 1e8:            # after 1973: an epoch, not seconds since the recording began
        import datetime
        when = datetime.datetime.fromtimestamp(t, datetime.timezone.utc).isoformat(timespec="milliseconds")
        when = when.replace("+00:00", " UTC")
    else:
        when = f"t = {t:.3f} s in the log"
    dur = report.t_end - report.t_start
    return " · ".join(x for x in (f"start {report.start_id}", Path(source).name if source else "", when,
                                  f"window {dur:.2f} s") if x)


def params_text(report) -> str:
    """The start's results as two lines: f_n, ζ, the learned parameters and their verdict."""
    a, lr = report.analysis, report.analysis.learning
    line1 = (f"f_n {_fmt(a.natural_frequency_hz)} Hz   ζ {_fmt(a.damping_ratio, '.4f')}   "
             f"Keq {_fmt(lr.keq, '.1f')} N·m/rad   i {_fmt(lr.gear_ratio, '.4f')}   "
             f"J_ISG {_fmt(lr.inertia_isg, '.5f')}   J_ICE {_fmt(lr.inertia_ice, '.5f')} kg·m²")
    reasons = "; ".join(a.reasons)
    if lr.accepted:
        verdict = "learned parameters accepted" + (f" · notes: {reasons}" if reasons else "")
    else:
        verdict = "learned parameters rejected: " + (reasons or "(no reason given)")
    import textwrap
    line2 = textwrap.shorten(verdict, 150, placeholder=" …")
    return line1 + "\n" + line2


def plot_start(path, report, config, true=None, title=""):
    """The figure of one start, from its ``report.window``."""
    import matplotlib.pyplot as plt
    w = report.window
    t = w.t - w.t[0]
    fs = 1.0 / w.ts
    res = report.analysis.resonance
    fig, (ax1, ax2, ax3) = plt.subplots(3, 1, figsize=(12, 9.5), sharex=True,
                                        gridspec_kw={"height_ratios": [1, 1, 1.3]})
    fig.suptitle(figure_title(report, title), fontsize=10, y=0.995)
    fig.text(0.5, 0.955, params_text(report), ha="center", va="top", fontsize=8.5, family="monospace",
             bbox={"boxstyle": "round", "fc": "white", "ec": "grey"})
    outside = {"loc": "upper left", "bbox_to_anchor": (1.01, 1.0), "fontsize": 8, "borderaxespad": 0}
    ax1.plot(t, w.engine_speed * RPM_PER_RAD_S, label="engine")
    ax1.plot(t, w.isg_speed * RPM_PER_RAD_S, label="ISG")
    ax1.set_ylabel("speed (rpm)")
    ax1.legend(**outside)
    ax2.plot(t, w.damper_torque, label="damper torque (estimate)")
    if true is not None:
        ax2.plot(t, true, "--", label="damper torque (true)")
    ax2.plot(t, w.isg_torque, ":", color="grey", label="ISG torque")
    ax2.set_ylabel("torque (N·m)")
    ax2.legend(**outside)
    f_max = min(config.f_max_hz, 0.74 * fs / 2)
    freqs, mag, coi = cwt.scalogram(w.spring_torque, fs, config.voices_per_octave, config.f_min_hz, f_max,
                                    pad="zero", detrend=config.detrend)
    mesh = ax3.pcolormesh(t, freqs, mag, shading="nearest", cmap="viridis")
    fig.colorbar(mesh, cax=ax3.inset_axes([1.01, 0, 0.015, 1]), label="|W| (N·m)")
    ax3.fill_between(t, np.minimum(coi, freqs.max()), freqs.min(), color="white", alpha=0.45, hatch="//",
                     edgecolor="grey", label="cone of influence")
    if math.isfinite(res.frequency_hz):
        ax3.axhline(res.frequency_hz, color="red", lw=1, ls="--")
        ax3.plot([res.time_s], [res.frequency_hz], "r+", ms=12,
                 label=f"resonance {res.frequency_hz:.2f} Hz, {res.amplitude:.1f} N·m")
    else:
        ax3.set_title(f"no resonance: {res.reason}", fontsize=9)
    ax3.set_yscale("log")
    ax3.set_ylim(freqs.min(), freqs.max())
    ticks = [f for f in (5, 7, 10, 15, 20, 30, 40, 60) if freqs.min() <= f <= freqs.max()]
    ax3.set_yticks(ticks, [str(f) for f in ticks])
    ax3.minorticks_off()
    ax3.set_ylabel("frequency (Hz)")
    ax3.set_xlabel("time in the start window (s)")
    ax3.legend(**{**outside, "bbox_to_anchor": (1.09, 1.0)})      # right of the colour bar
    fig.tight_layout(rect=(0, 0, 1, 0.925))
    fig.savefig(path, dpi=100)
    plt.close(fig)


def _fmt(v, spec=".3f"):
    return "-" if v is None or (isinstance(v, float) and not math.isfinite(v)) else format(v, spec)


def print_table(starts, aborted, out=None) -> None:
    """The starts as a table (a ``source`` column, the log's file name, when they come from
    several logs: start ids run on across the logs, as the ECU's do), then the aborted starts."""
    out = out or sys.stdout
    several = len({d.get("source") for d in starts}) > 1
    head = ("start", "t_start", "t_end", "res Hz", "amp N·m", "band Hz", "f_n Hz", "zeta", "Keq",
            "i", "J_ISG", "J_ICE", "params")
    rows = []
    for d in starts:
        lo, hi = d["band_hz"]
        rows.append((str(d["start_id"]), _fmt(d["t_start"]), _fmt(d["t_end"]), _fmt(d["resonance_frequency_hz"]),
                     _fmt(d["resonance_amplitude_nm"], ".1f"), f"{_fmt(lo, '.2f')}-{_fmt(hi, '.2f')}",
                     _fmt(d["natural_frequency_hz"]), _fmt(d["damping_ratio"], ".4f"), _fmt(d["keq"], ".1f"),
                     _fmt(d["gear_ratio"], ".4f"), _fmt(d["inertia_isg"], ".5f"), _fmt(d["inertia_ice"], ".5f"),
                     "accepted" if d["params_accepted"] else "rejected: " + "; ".join(d["reasons"])))
    left = {0, len(head) - 1}
    if several:
        head = head[:1] + ("source",) + head[1:]
        rows = [r[:1] + (Path(str(d.get("source"))).name,) + r[1:] for r, d in zip(rows, starts)]
        left = {0, 1, len(head) - 1}
    widths = [max(len(r[i]) for r in rows + [head]) for i in range(len(head))]
    for r in [head] + rows if rows else []:
        cells = (c.ljust(w) if i in left else c.rjust(w) for i, (c, w) in enumerate(zip(r, widths)))
        print("  ".join(cells).rstrip(), file=out)
    for a in aborted:
        print(f"start {a['start_id']} aborted at t = {a['t']:.3f} s ({a['source']}): {a['reason']}", file=out)
