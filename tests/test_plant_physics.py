"""Pure physics tests of the plant: modal analysis, torque laws, parameters, start-up, numerics."""
import json
from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given, strategies as st

from plant import model
from plant.params import (Drivetrain, ParamsError, PlantParams, load_params, params_from_dict,
                          with_scenario)
from plant.simulate import Disturbances, simulate

DT = Drivetrain()


def test_default_natural_frequencies_and_critical_speed():
    assert model.natural_frequencies(DT, 1)[1] == pytest.approx(13.64, abs=0.01)
    assert model.natural_frequencies(DT, 2)[1] == pytest.approx(14.53, abs=0.01)
    assert model.critical_speeds_rpm(DT, 2.0, 2)[0] == pytest.approx(435.9, abs=1.0)


def test_solve_unknowns_reproduces_defaults():
    solved = model.solve_unknowns(DT)
    assert solved.J3 == pytest.approx(DT.J3, rel=1e-4)
    assert solved.K23_stage1 == pytest.approx(DT.K23_stage1, rel=1e-4)


def _nearly_2dof(k56=DT.K56):
    """6-DOF whose J2..J5 are negligible, J1/J6 carrying the reduced inertias, no backlash,
    single-stage damper: physically a 2-mass oscillator with the springs in series."""
    red = model.reduce_to_2dof(DT)
    tiny = 1e-6
    return replace(DT, J1=red.inertia_ice, J2=tiny, J3=tiny, J4=tiny, J5=tiny, K56=k56,
                   J6=red.inertia_isg, backlash_angle=1e-9, K23_stage1=DT.K23_stage2)


def test_six_dof_with_negligible_intermediate_inertias_matches_2dof_reduction():
    dt = _nearly_2dof()
    f6 = model.natural_frequencies(dt, 2)[1]
    f2 = model.reduce_to_2dof(dt).natural_frequency_hz
    assert abs(f6 - f2) / f2 < 1e-3, (f6, f2)


@pytest.mark.parametrize("k56", [1e4, 1e6, 1e9])
def test_six_dof_nearly_2dof_matches_series_spring_oscillator(k56):
    """Reference for the test above: ω² = Keq·(1/J_ICE + 1/(i²·J_ISG)), springs in series
    with K56 referred to the engine side as i²·K56 (agrees to about 1e-6)."""
    dt = _nearly_2dof(k56)
    i = dt.gear_ratio
    keq = 1.0 / (1 / dt.K12 + 1 / dt.K23_stage2 + 1 / dt.K34 + 1 / dt.K45 + 1 / (i * i * dt.K56))
    j_ice, j_isg = dt.J1 + dt.J2, (dt.J3 + dt.J4) / i ** 2 + dt.J5 + dt.J6
    f_ref = np.sqrt(keq * (1 / j_ice + 1 / (i * i * j_isg))) / (2 * np.pi)
    assert model.natural_frequencies(dt, 2)[1] == pytest.approx(f_ref, rel=1e-5)


@pytest.mark.parametrize("law,edge", [(model.damper_torque, DT.damper_limit_angle),
                                      (model.mesh_torque, DT.backlash_angle)])
def test_torque_laws_continuous_at_the_kinks(law, edge):
    eps = 1e-9
    slope = max(DT.K23_stage2, DT.K45)
    for x in (edge, -edge):
        assert abs(law(DT, x + eps) - law(DT, x - eps)) <= 2 * eps * slope * 1.001


@given(st.floats(-1.0, 1.0, allow_nan=False))
def test_torque_laws_are_odd(x):
    assert model.damper_torque(DT, -x) == -model.damper_torque(DT, x)
    assert model.mesh_torque(DT, -x) == -model.mesh_torque(DT, x)


# --- parameter files -----------------------------------------------------------------------

def write(tmp_path, name, text):
    path = tmp_path / name
    path.write_text(text, encoding="utf-8")
    return path


@pytest.mark.parametrize("data,needle", [
    ({"drivetrain": {"J7": 1.0}}, "J7"),
    ({"drivetrain": {"J3": 0.0}}, "J3"),
    ({"drivetrain": {"K23_stage2": -5.0}}, "K23_stage2"),
    ({"scenario": {"idle_speed_rpm": "fast"}}, "idle_speed_rpm"),
    ({"drivetrain": {"K12": True}}, "K12"),
    ({"engine": {}}, "engine"),
])
def test_bad_parameter_files_name_file_and_key(tmp_path, data, needle):
    path = write(tmp_path, "p.json", json.dumps(data))
    with pytest.raises(ParamsError) as err:
        load_params(path)
    assert needle in str(err.value) and str(path) in str(err.value)


def test_missing_key_with_require_all():
    data = PlantParams().to_dict()
    del data["drivetrain"]["C23"]
    with pytest.raises(ParamsError, match="C23"):
        params_from_dict(data, require_all=True)
    data["drivetrain"]["C23"] = 1.7
    assert params_from_dict(data, require_all=True) == PlantParams()


@pytest.mark.parametrize("name,text", [("bad.json", "{not json"), ("bad.toml", "a = = 1")])
def test_unparsable_file(tmp_path, name, text):
    path = write(tmp_path, name, text)
    with pytest.raises(ParamsError, match=str(path)):
        load_params(path)


def test_toml_file_loads(tmp_path):
    path = write(tmp_path, "p.toml", "[drivetrain]\nJ1 = 0.2\n[scenario]\nidle_speed_rpm = 900\n")
    params = load_params(path)
    assert params.drivetrain.J1 == 0.2 and params.scenario.idle_speed_rpm == 900.0


# --- the start-up scenario -----------------------------------------------------------------

def run_start(**kw):
    samples = list(simulate(PlantParams(), starts=1, idle_s=1.0, cycle_s=0.01, **kw))
    phase = np.array([s.phase for s in samples])
    return samples, phase


@pytest.fixture(scope="module")
def default_start():
    return run_start()


def test_default_start_reaches_idle_and_passes_critical_speed(default_start):
    samples, phase = default_start
    speed = np.array([s.engine_speed_rpm for s in samples])
    end_of_fire = np.flatnonzero(phase == "fire")[-1]
    assert speed[end_of_fire] == pytest.approx(1450.0, rel=0.05)
    crank = speed[phase == "crank"]
    critical = model.critical_speeds_rpm(DT)[0]
    assert crank.min() < critical < crank.max()


def test_damper_torque_peak_during_crank_dominates_idle(default_start):
    samples, phase = default_start
    torque = np.array([s.damper_torque_true for s in samples])
    idle = np.flatnonzero(phase == "idle")
    late_idle = torque[idle[len(idle) // 2:]]           # second half of the idle phase
    ratio = np.abs(torque[phase == "crank"]).max() / late_idle.std()
    # measured 178 (peak 278 N·m vs 1.57 N·m RMS variation): the crank resonance dominates
    assert ratio >= 20.0, f"crank peak / idle RMS = {ratio:.1f}"


def test_integration_converges():
    """Damper torque at step 0.5 ms vs 0.05 ms (cycle 10 ms).

    Measured: max |ΔT| / peak |T| = 1.99 % (0.2 ms: 1.6 %, 0.1 ms: 1.8 %, 1 ms: 4.6 %).  The
    remainder is the inputs (PI controllers, compression torque) held per step, not the
    exactly discretised linear regimes.  Bound: 3 %.
    """
    coarse = np.array([s.damper_torque_true for s in simulate(
        PlantParams(), starts=1, idle_s=1.0, cycle_s=0.01, step_s=0.0005)])
    fine = np.array([s.damper_torque_true for s in simulate(
        PlantParams(), starts=1, idle_s=1.0, cycle_s=0.01, step_s=0.00005)])
    assert coarse.shape == fine.shape
    rel = np.abs(coarse - fine).max() / np.abs(fine).max()
    assert rel < 0.03, f"max |ΔT|/peak = {rel:.4f}"


def short_run(noise=0.0, dist=0.0, seed=0):
    params = with_scenario(PlantParams(), rest_time_s=0.05)
    return list(simulate(params, starts=1, idle_s=0.1, cycle_s=0.01,
                         disturbances=Disturbances(noise, dist, seed), initial_rest_s=0.05))


def test_deterministic_per_seed_and_noise_changes_samples():
    assert short_run(2.0, 3.0, seed=7) == short_run(2.0, 3.0, seed=7)
    assert short_run(2.0, 3.0, seed=7) != short_run(2.0, 3.0, seed=8)
    assert short_run(2.0, 0.0) != short_run()
    assert short_run(0.0, 3.0) != short_run()
