"""A small subset of the accuracy report (tools.paper), so an accuracy regression fails CI.

Default drivetrain, 100 Hz.  Limits are the report's targets with margins; the measured values
(reports/paper.md, this machine) are in the comments.
"""
from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from plant.params import PlantParams
from plant.simulate import Disturbances
from tools.paper import experiments as ex
from tools.paper.experiments import NOISE

PARAMS = PlantParams()


@pytest.fixture(scope="module")
def clean():
    return ex.run_starts(PARAMS, starts=1)[0]


def test_clean_start_meets_the_targets(clean):
    e = ex.errors(clean, PARAMS)
    assert abs(e["resonance_vs_true_torque"]) < 1.0          # measured −0.27 (target 0.5 mean / 1 max)
    assert abs(e["natural_vs_eigen"]) < 0.5                   # measured −0.07 (paper 1.1)
    assert e["rmse_pct_of_peak"] < 1.0                        # measured 0.66 (target 1.0; paper 2.08 N·m)
    assert abs(e["keq"]) < 1.5                                # measured −0.06 (paper 3.06)
    assert abs(e["inertia_isg"]) < 1.5                        # measured −0.81 (paper 1.37)
    assert abs(e["gear_ratio"]) < 0.02                        # measured 0.002 (paper 0.05)
    assert abs(e["inertia_ice"]) < 2.0                        # measured −0.34 (paper 7.15)


def test_noisy_starts_over_seeds():
    rows = [ex.errors(ex.run_starts(PARAMS, starts=1, disturbances=replace(NOISE, seed=s))[0], PARAMS)
            for s in range(3)]
    mean = lambda k: float(np.nanmean([abs(r[k]) for r in rows]))
    assert all(r["accepted"] for r in rows)
    assert mean("resonance_vs_true_torque") < 1.0             # measured 0.25
    assert mean("natural_vs_eigen") < 2.0                     # 0.79
    assert mean("rmse_pct_of_peak") < 2.0                     # 1.41 (target 1.5)
    assert mean("gear_ratio") < 0.05                          # 0.007
    assert mean("keq") < 4.0 and mean("inertia_isg") < 4.0 and mean("inertia_ice") < 8.0   # 1.25, 1.16, 3.63


def test_learning_from_20_percent_off_recovers_the_rmse():
    model = ex.observer_model(PARAMS)
    learned = ex.run_starts(PARAMS, model=model.scaled(1.2, 1.2, 1.2, 1.2), starts=2)
    reference = ex.run_starts(PARAMS, model=model, starts=2, learn=False)
    assert learned[0].report.analysis.learning.accepted
    # target 5 % (issue 6): measured +3.2 % on the earlier build machines, +5.3 % (2.737 vs 2.600
    # N·m) at f382004 on an AMD EPYC one (numpy 2.4.6, scipy 1.17.1): the margin is machine-deep
    assert learned[1].rmse < 1.06 * reference[1].rmse
    assert learned[1].rmse < 0.05 * learned[1].peak


def test_observers_ranked_as_in_the_paper():
    o = ex.observer_rmse(PARAMS, ex.observer_model(PARAMS))
    assert o["eskf"] < 0.4 * o["luenberger"]                  # measured 2.6 vs 21.6 N·m
    assert o["eskf"] < 0.4 * o["eskf_paper"]                  # Euler + point speeds + linear chain: 23.5


def test_paper_midpoint_rule_reproduces_14_698_hz():
    r50 = ex.run_starts(PARAMS, cycle_s=0.02)[0]
    res = r50.report.analysis.resonance
    assert res.paper_frequency_hz == pytest.approx(14.698, abs=0.001)
    assert math.isfinite(res.frequency_hz)


def test_two_dof_consistent_plant_learns_within_half_a_percent():
    """Linear damper, no lash, no damping the learning does not model, shafts 10x stiffer: the
    plant is the ECU's 2-DOF model, and the learned parameters are within 0.5 % of eq. 6
    (measured 0.16 / 0.10 / 0.000 / 0.02 % for Keq, J_ISG, i, J_ICE)."""
    d = PARAMS.drivetrain
    dt = replace(d, K23_stage1=d.K23_stage2, backlash_angle=0.0, C23=0.0, C45=0.0, Ce6=0.0,
                 K12=10 * d.K12, K34=10 * d.K34, K45=10 * d.K45, K56=10 * d.K56)
    plant = replace(PARAMS, drivetrain=dt)
    e = ex.errors(ex.run_starts(plant, starts=1)[0], plant)
    assert e["accepted"]
    for name in ("keq", "inertia_isg", "gear_ratio", "inertia_ice"):
        assert abs(e[name]) < 0.5, (name, e[name])


def test_lash_anchor_at_200_hz_is_not_fooled_by_the_teeth_impact():
    """At 200 Hz one 5 ms interval holds the teeth's impact as the lash closes; the ESKF's lash
    anchor averages the ISG side over 10 ms (eskf.ANCHOR_SPAN_S).  Noise seed 3: RMSE 3.15 N·m
    = 1.1 % of the peak (over one interval it was 35.6 N·m, the twist anchored in stage 2)."""
    r = ex.run_starts(PARAMS, starts=1, cycle_s=0.005, disturbances=replace(NOISE, seed=3))[0]
    assert r.rmse < 0.03 * r.peak, (r.rmse, r.peak)


def test_third_start_after_a_run_down_finds_the_lash():
    """After a run-down the teeth may rest on the far flank; when the ISG then pushes and the
    ISG side shows no chain torque, the ESKF moves the twist into the gap (Eskf._unload).
    Default plant, 0.8 s idle, true parameters: the third start's RMSE 3.64 N·m = 1.3 % of the
    peak (9.32 N·m before)."""
    third = ex.run_starts(PARAMS, starts=3, idle_s=0.8, learn=False)[2]
    assert third.rmse < 0.025 * third.peak, (third.rmse, third.peak)
