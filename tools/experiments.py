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
from ecu.frames import Sample
from ecu.model import DrivetrainModel
from ecu.pipeline import EcuPipeline, StartReport
from plant.model import drivetrain_mode, reduce_to_2dof
from plant.params import PlantParams
from plant.simulate import Disturbances, simulate

RAD_S_PER_RPM = 2 * math.pi / 60
RES_SPEED_RPM, RES_TORQUE_NM = 0.125, 0.05      # DBC resolutions


def observer_model(params: PlantParams, chain: str = "piecewise") -> DrivetrainModel:
    """The ECU's nominal model for a plant: eq.-6 reduction + the plant's design data."""
    dt = params.drivetrain
    red = reduce_to_2dof(dt)
    return DrivetrainModel(keq=red.keq, gear_ratio=red.gear_ratio, inertia_isg=red.inertia_isg,
                           inertia_ice=red.inertia_ice, backlash_angle=dt.backlash_angle,
                           damper_limit_angle=dt.damper_limit_angle,
                           damper_stiffness_stage1=dt.K23_stage1, damper_stiffness_stage2=dt.K23_stage2,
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
               learn: bool = True, idle_s: float = 0.4) -> list[StartResult]:
    """Simulate `starts` starts and run the ECU pipeline; one StartResult per analysed start."""
    model = model or observer_model(params)
    pipe = EcuPipeline(model=model, tuning=tuning, analysis_config=config, learn=learn, cycle_s=cycle_s)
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
    return {
        "resonance_vs_true_torque": pct(a.resonance.frequency_hz, result.true_resonance.frequency_hz),
        "paper_rule_vs_true_torque": pct(a.resonance.paper_frequency_hz, result.true_resonance.frequency_hz),
        "resonance_vs_eigen": pct(a.resonance.frequency_hz, mode.natural_frequency_hz),
        "natural_vs_eigen": pct(a.natural_frequency_hz, mode.natural_frequency_hz),
        "damping_vs_eigen": pct(a.damping_ratio, mode.damping_ratio),
        "keq": pct(lr.keq, red.keq), "inertia_isg": pct(lr.inertia_isg, red.inertia_isg),
        "gear_ratio": pct(lr.gear_ratio, red.gear_ratio), "inertia_ice": pct(lr.inertia_ice, red.inertia_ice),
        "rmse_nm": result.rmse, "rmse_pct_of_peak": 100.0 * result.rmse / result.peak,
        "accepted": lr.accepted,
    }
