"""Experiment runner for the accuracy report: plant → (quantised frames) → ECU pipeline → metrics.

Pure computation (no files): each function simulates with the real plant, feeds the real ECU
pipeline the samples the bus would carry (values quantised to the DBC resolution), and
compares with the truth: the 6-DOF eigen-analysis, the CWT of the true damper torque, and the
eq.-6 reduced parameters.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

from ecu import cwt
from ecu.analysis import AnalysisConfig
from ecu.eskf import EskfTuning
from ecu.model import DrivetrainModel
from ecu.pipeline import EcuPipeline, StartReport
from ecu.plausibility import Plausibility
from ecu.sample import Sample
from plant.model import drivetrain_mode, reduce_to_2dof
from plant.params import PlantParams
from plant.simulate import Disturbances, simulate

RAD_S_PER_RPM = 2 * math.pi / 60
RES_SPEED_RPM, RES_TORQUE_NM = 0.125, 0.05      # DBC resolutions
NOISE = Disturbances(speed_noise_rpm=0.5, isg_disturbance_nm=2.0)   # our Fig. 11 analogue (edge jitter)


def observer_model(params: PlantParams, chain: str = "piecewise") -> DrivetrainModel:
    """The ECU's nominal model for a plant: eq.-6 reduction + the plant's design data."""
    dt = params.drivetrain
    red = reduce_to_2dof(dt)
    return DrivetrainModel(keq=red.keq, gear_ratio=red.gear_ratio, inertia_isg=red.inertia_isg,
                           inertia_ice=red.inertia_ice, backlash_angle=dt.backlash_angle,
                           damper_limit_angle=dt.damper_limit_angle,
                           damper_stiffness_stage1=dt.K23_stage1, damper_stiffness_stage2=dt.K23_stage2,
                           damper_damping=dt.C23, isg_damping=dt.Ce6,
                           chain=chain)


@dataclass
class StartResult:
    report: StartReport
    t: np.ndarray
    estimate: np.ndarray       # ESKF damper torque over the window, N·m
    truth: np.ndarray          # true damper torque at the same instants, N·m
    true_resonance: cwt.Resonance
    engine_speed_rpm: np.ndarray = field(default=None)

    @property
    def rmse(self) -> float:
        return float(np.sqrt(np.mean((self.estimate - self.truth) ** 2)))

    @property
    def peak(self) -> float:
        return float(np.max(np.abs(self.truth)))


def run_starts(params: PlantParams, model: DrivetrainModel | None = None, starts: int = 1,
               cycle_s: float = 0.01, disturbances: Disturbances = Disturbances(),
               tuning: EskfTuning = EskfTuning(), config: AnalysisConfig = AnalysisConfig(),
               learn: bool = True, idle_s: float = 0.4,
               plausibility: Plausibility = Plausibility(gear_ratio_tolerance=None)) -> list[StartResult]:
    """Simulate `starts` starts and run the ECU pipeline; one StartResult per analysed start.
    The paper learns i like the other three (Table 3 starts all four 20 % off), so by default
    the gear ratio is not held to the nominal model's (ecu.plausibility; the ECU's default is)."""
    model = model or observer_model(params)
    pipe = EcuPipeline(model=model, tuning=tuning, analysis_config=config, learn=learn, cycle_s=cycle_s,
                       plausibility=plausibility)
    q = lambda v, r: float(np.round(v / r) * r)
    rows, results = [], []
    for k, s in enumerate(simulate(params, starts=starts, idle_s=idle_s, cycle_s=cycle_s,
                                   disturbances=disturbances)):
        sample = Sample(s.t, cycle_s, q(s.engine_speed_rpm, RES_SPEED_RPM) * RAD_S_PER_RPM,
                        q(s.isg_speed_rpm, RES_SPEED_RPM) * RAD_S_PER_RPM, q(s.isg_torque_nm, RES_TORQUE_NM),
                        s.fuel_injection, k)
        events = pipe.feed(sample)
        rows.append((s.t, pipe.eskf.damper_torque, s.damper_torque_true, s.engine_speed_rpm))
        for ev in events:
            if isinstance(ev, StartReport):
                arr = np.array([r for r in rows if ev.t_start - 1e-9 <= r[0] <= ev.t_end + 1e-9])
                fs = 1.0 / cycle_s
                true_res = cwt.find_resonance(arr[:, 2], fs, config.voices_per_octave, f_min=config.f_min_hz,
                                              f_max=min(config.f_max_hz, 0.74 * fs / 2), detrend=config.detrend)
                results.append(StartResult(ev, arr[:, 0], arr[:, 1], arr[:, 2], true_res, arr[:, 3]))
    return results


def errors(result: StartResult, params: PlantParams) -> dict:
    """Relative errors (%) of one start against the named truths."""
    a = result.report.analysis
    lr = a.learning
    red = reduce_to_2dof(params.drivetrain)
    mode = drivetrain_mode(params.drivetrain)
    pct = lambda v, t: 100.0 * (v / t - 1.0) if (v is not None and math.isfinite(v)) else math.nan
    # a rejected learning result is not used by the ECU (it keeps the previous set): no error
    learned = (lambda name, t: pct(getattr(lr, name), t)) if lr.accepted else (lambda name, t: math.nan)
    return {
        "resonance_vs_true_torque": pct(a.resonance.frequency_hz, result.true_resonance.frequency_hz),
        "paper_rule_vs_true_torque": pct(a.resonance.paper_frequency_hz, result.true_resonance.frequency_hz),
        "resonance_vs_eigen": pct(a.resonance.frequency_hz, mode.natural_frequency_hz),
        "natural_vs_eigen": pct(a.natural_frequency_hz, mode.natural_frequency_hz),
        "damping_vs_eigen": pct(a.damping_ratio, mode.damping_ratio),
        "keq": learned("keq", red.keq), "inertia_isg": learned("inertia_isg", red.inertia_isg),
        "gear_ratio": learned("gear_ratio", red.gear_ratio), "inertia_ice": learned("inertia_ice", red.inertia_ice),
        "rmse_nm": result.rmse, "rmse_pct_of_peak": 100.0 * result.rmse / result.peak,
        "accepted": lr.accepted,
    }


# ---- baseline observer (Figs. 10/12) ---------------------------------------------------------
class LuenbergerObserver:
    """Fixed-gain observer on the 3-state model [ω_ICE, ω_ISG, θ] without a disturbance state,
    gain from the steady-state Kalman filter (LQE) of that model, linear chain, point speeds,
    exact ZOH discretisation.  Stands in for the paper's H2-optimal LMI observer (cvxpy with an
    SDP solver is not among this project's dependencies): both are fixed-gain linear observers
    without the extended state, which is the difference the comparison is about."""

    def __init__(self, model: DrivetrainModel, ts: float, q_torque: float = 2.5e3, sigma_rpm: float = 0.5):
        from scipy.linalg import expm, solve_discrete_are

        i, ji, je, k = model.gear_ratio, model.inertia_isg, model.inertia_ice, model.keq
        a = np.array([[0, 0, -k / je], [0, 0, k / (ji * i)], [1, -1 / i, 0]], float)
        b = np.array([[0.0], [1.0 / ji], [0.0]])
        m = np.zeros((4, 4))
        m[:3, :3], m[:3, 3:] = a, b
        e = expm(m * ts)
        self.F, self.G = e[:3, :3], e[:3, 3]
        self.H = np.array([[1.0, 0, 0], [0, 1.0, 0]])
        g = np.diag([1 / je, 1 / ji, 0.0])
        q = g @ np.diag([q_torque, q_torque, 0.0]) @ g.T * ts + np.diag([0, 0, 1e-8])
        r = np.eye(2) * (sigma_rpm * RAD_S_PER_RPM) ** 2
        p = solve_discrete_are(self.F.T, self.H.T, q, r)
        self.K = p @ self.H.T @ np.linalg.inv(self.H @ p @ self.H.T + r)
        self.keq = k
        self.x = np.zeros(3)

    def step(self, isg_torque: float, engine_speed: float, isg_speed: float) -> float:
        x = self.F @ self.x + self.G * isg_torque
        self.x = x + self.K @ (np.array([engine_speed, isg_speed]) - self.H @ x)
        return self.keq * self.x[2]


def observer_rmse(params: PlantParams, model: DrivetrainModel, cycle_s: float = 0.01,
                  disturbances: Disturbances = Disturbances()) -> dict:
    """Damper-torque RMSE over the first start window: ESKF (ours), ESKF as printed (Euler,
    point speeds, linear chain) and the fixed-gain baseline, all on the same frames."""
    from ecu.eskf import Eskf

    filters = {"eskf": Eskf(model), "eskf_paper": Eskf(replace(model, chain="linear"),
                                                       EskfTuning(discretisation="euler", speed_model="point"))}
    base = LuenbergerObserver(model, cycle_s)
    q = lambda v, r: float(np.round(v / r) * r)
    err = {name: [] for name in (*filters, "luenberger")}
    peak = 0.0
    for s in simulate(params, starts=1, idle_s=0.3, cycle_s=cycle_s, disturbances=disturbances):
        u, we, wi = q(s.isg_torque_nm, RES_TORQUE_NM), q(s.engine_speed_rpm, RES_SPEED_RPM) * RAD_S_PER_RPM, \
            q(s.isg_speed_rpm, RES_SPEED_RPM) * RAD_S_PER_RPM
        for f in filters.values():
            f.step(cycle_s, u, we, wi)
        est_base = base.step(u, we, wi)
        if s.phase in ("crank", "fire"):
            for name, f in filters.items():
                err[name].append(f.damper_torque - s.damper_torque_true)
            err["luenberger"].append(est_base - s.damper_torque_true)
            peak = max(peak, abs(s.damper_torque_true))
    out = {name: float(np.sqrt(np.mean(np.square(v)))) for name, v in err.items()}
    out["peak_nm"] = peak
    return out


# ---- drivetrain sweep (beyond the paper) -------------------------------------------------------
def sweep_drivetrains(f_lo: float = 9.0, f_hi: float = 22.0) -> list[PlantParams]:
    """Drivetrains whose damper mode lies in [f_lo, f_hi] Hz: damper stiffness × s_k, the
    inertias on both sides of the damper × s_j (stiff springs unchanged)."""
    from plant.model import natural_frequencies

    base = PlantParams()
    d = base.drivetrain
    out = []
    for s_k in (0.45, 0.7, 1.0, 1.4, 2.0, 2.25):
        for s_j in (0.75, 1.0, 1.35):
            dt = replace(d, K23_stage1=d.K23_stage1 * s_k, K23_stage2=d.K23_stage2 * s_k, C23=d.C23 * s_k ** 0.5,
                         J1=d.J1 * s_j, J2=d.J2 * s_j, J3=d.J3 * s_j, J5=d.J5 * s_j)
            f2 = natural_frequencies(dt, 2)[1]
            if f_lo <= f2 <= f_hi:
                out.append(replace(base, drivetrain=dt))
    return out


def learning_convergence(result: StartResult, model: DrivetrainModel, config: AnalysisConfig = AnalysisConfig(),
                         step_s: float = 0.05) -> list[dict]:
    """Learned parameters using only the window up to t, for t across the window (Fig. 13)."""
    from ecu.analysis import Window, learn

    rep = result.report
    w = rep.window
    out = []
    for t_end in np.arange(w.t[0] + 0.15, w.t[-1] + 1e-9, step_s):
        n = int(np.searchsorted(w.t, t_end, side="right"))
        part = Window(w.ts, w.t[:n], w.engine_speed[:n], w.isg_speed[:n], w.isg_torque[:n],
                      w.damper_torque[:n], w.fired[:n], w.filled[:n], None if w.valid is None else w.valid[:n])
        lr = learn(part, model, config)
        out.append({"t": float(t_end - w.t[0]), **{k: getattr(lr, k) for k in ("keq", "inertia_isg", "gear_ratio", "inertia_ice")},
                    "accepted": lr.accepted})
    return out
