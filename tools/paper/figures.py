"""PNG figures of the accuracy report (matplotlib, optional extra `plot`)."""
from __future__ import annotations

from pathlib import Path

import numpy as np


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def make_figures(out: Path, params, default) -> dict:
    plt = _plt()
    from ecu import cwt
    from plant.simulate import simulate
    from tools.paper import experiments as ex

    figs = {}
    # Fig. 5 analogue: the start-up response
    samples = [s for s in simulate(params, starts=1, idle_s=0.4, cycle_s=0.001) if s.start_id == 1]
    t = np.array([s.t for s in samples])
    t -= t[0]
    fig, ax = plt.subplots(4, 1, figsize=(8, 9), sharex=True)
    ax[0].plot(t, [s.isg_torque_nm for s in samples], label="ISG torque")
    ax[0].plot(t, [s.engine_torque_true for s in samples], label="engine torque", alpha=0.7)
    ax[0].set_ylabel("N·m")
    ax[0].legend(loc="upper right")
    ax[1].plot(t, [s.engine_speed_rpm for s in samples], label="engine")
    ax[1].plot(t, [s.isg_speed_rpm / params.drivetrain.gear_ratio for s in samples], label="ISG / i")
    ax[1].axhline(435.9, color="grey", ls=":", label="2nd-order critical speed")
    ax[1].set_ylabel("rpm")
    ax[1].legend(loc="lower right")
    ax[2].plot(t, [s.damper_torque_true for s in samples], color="C3")
    ax[2].set_ylabel("damper torque N·m")
    ax[3].plot(t, [s.damper_twist_true for s in samples], color="C4")
    ax[3].axhline(-params.drivetrain.damper_limit_angle, color="grey", ls=":")
    ax[3].set_ylabel("damper twist rad")
    ax[3].set_xlabel("time since the start began (s)")
    fig.suptitle("Start-up response of the 6-DOF plant (Fig. 5 analogue)")
    fig.tight_layout()
    fig.savefig(out / "fig5_startup.png", dpi=90)
    plt.close(fig)
    figs["fig5"] = "fig5_startup.png"

    # estimate vs truth and the scalogram of the first start at 100 Hz
    r = ex.run_starts(params)[0]
    freqs, mag, coi = cwt.scalogram(r.estimate, 100.0, 15, f_min=5.0, f_max=37.0, detrend="highpass")
    fig, ax = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    tt = r.t - r.t[0]
    ax[0].plot(tt, r.truth, label="true damper torque")
    ax[0].plot(tt, r.estimate, "--", label=f"ESKF (RMSE {r.rmse:.2f} N·m)")
    ax[0].set_ylabel("N·m")
    ax[0].legend()
    ax[1].pcolormesh(tt, freqs, mag, shading="auto")
    ax[1].plot(tt, np.minimum(coi, freqs.max()), "w--", lw=1)
    f_res = r.report.analysis.resonance.frequency_hz
    ax[1].axhline(f_res, color="r", lw=1, label=f"resonance {f_res:.3f} Hz")
    ax[1].set_ylim(freqs.min(), freqs.max())
    ax[1].set_ylabel("Hz")
    ax[1].set_xlabel("time in the start window (s)")
    ax[1].legend(loc="upper right")
    fig.tight_layout()
    fig.savefig(out / "fig10_estimate_scalogram.png", dpi=90)
    plt.close(fig)
    figs["fig10"] = "fig10_estimate_scalogram.png"

    # Fig. 13 analogue: convergence of the learned parameters
    conv = default["learning"]["convergence"]
    truth = default["learning"]["truth"]
    fig, ax = plt.subplots(2, 2, figsize=(8, 6), sharex=True)
    for a, name in zip(ax.flat, ("keq", "inertia_isg", "gear_ratio", "inertia_ice")):
        a.plot([c["t"] for c in conv], [c[name] for c in conv], "o-")
        a.axhline(truth[name], color="grey", ls=":")
        a.set_title(name)
    fig.suptitle("Learned parameters vs the length of the window used (20 % off nominal)")
    fig.tight_layout()
    fig.savefig(out / "fig13_convergence.png", dpi=90)
    plt.close(fig)
    figs["fig13"] = "fig13_convergence.png"

    # Figs. 16/18 analogue
    fig, ax = plt.subplots(1, 2, figsize=(10, 4))
    vpo = default["vpo"]
    ax[0].plot([v[0] for v in vpo], [v[1] for v in vpo], "o-", label="ours (refined)")
    ax[0].plot([v[0] for v in vpo], [v[2] for v in vpo], "s--", label="paper's midpoint rule")
    ax[0].plot([v[0] for v in vpo], [v[5] for v in vpo], ":", label="true-torque peak")
    ax[0].set_xlabel("voices per octave (50 Hz)")
    ax[0].set_ylabel("Hz")
    ax[0].legend()
    rate = [r_ for r_ in default["rate"] if np.isfinite(r_[1])]
    ax[1].semilogx([v[0] for v in rate], [v[1] for v in rate], "o-", label="ours")
    ax[1].semilogx([v[0] for v in rate], [v[2] for v in rate], "s--", label="paper's rule")
    ax[1].semilogx([v[0] for v in rate], [v[4] for v in rate], ":", label="true-torque peak")
    ax[1].set_xlabel("sample rate (Hz), VPO 15")
    ax[1].legend()
    fig.tight_layout()
    fig.savefig(out / "fig16_18_vpo_rate.png", dpi=90)
    plt.close(fig)
    figs["fig16"] = "fig16_18_vpo_rate.png"
    return figs
