"""Pure-function tests of the ECU's numeric core: ESKF, learning, start detection, analysis."""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from ecu.discrete import discretise, segment_model
from ecu.eskf import Eskf, EskfTuning
from ecu.sample import Sample
from ecu.learning import two_dof_mode
from ecu.model import DrivetrainModel
from ecu.pipeline import EcuPipeline, StartAborted, StartReport
from ecu.plausibility import Plausibility
from ecu.startup import StartConfig, StartDetector
from plant.model import drivetrain_mode, reduce_to_2dof
from plant.params import PlantParams, with_drivetrain, with_scenario
from plant.simulate import Disturbances, simulate

RAD_S_PER_RPM = 2 * np.pi / 60
LINEAR = DrivetrainModel(chain="linear")


def _two_dof_run(model, ts=0.01, duration=1.5):
    """Exact 2-DOF response (fine RK45, the model's ISG drag included) to a smooth ISG torque
    and a crank-periodic engine torque; returns mean speeds and mean torque per interval, and
    the true shaft torque."""
    from scipy.integrate import solve_ivp

    i, ji, je, k, drag = model.gear_ratio, model.inertia_isg, model.inertia_ice, model.keq, model.isg_damping

    def torque_isg(t):
        return 80.0 + 30.0 * np.sin(2 * np.pi * 3 * t)

    def rhs(t, z):
        we, wi, th, pe, pi_, ui = z
        f = -40.0 - 45.0 * np.sin(2 * pe)
        return [(-k * th + f) / je, (k * th / i + torque_isg(t) - drag * wi) / ji, we - wi / i, we, wi, torque_isg(t)]

    t = np.arange(0.0, duration + ts / 2, ts)
    sol = solve_ivp(rhs, (0, t[-1]), [0, 0, 0, 0, 0, 0], t_eval=t, rtol=1e-10, atol=1e-12, max_step=1e-4)
    z = sol.y
    return (np.diff(z[3]) / ts, np.diff(z[4]) / ts, np.diff(z[5]) / ts, k * z[2, 1:])


def test_eskf_tracks_a_2dof_plant_exactly_in_the_noise_free_limit():
    m_e, m_i, u, shaft = _two_dof_run(LINEAR)
    kf = Eskf(LINEAR, EskfTuning(speed_sigma_rpm=0.001))
    err = []
    for k in range(len(u)):
        kf.step(0.01, u[k], m_e[k], m_i[k])
        err.append(kf.damper_torque - shaft[k])
    err = np.array(err)
    peak = np.max(np.abs(shaft))
    assert np.sqrt(np.mean(err[50:] ** 2)) < 1e-3 * peak      # measured 0.02 N·m of 256
    assert abs(err[-1]) < 1e-3 * peak


def test_point_speed_eskf_tracks_the_2dof_plant():
    """The paper's printed filter (speed_model="point": H reads states 0, 1, inside the kept
    block of the Joseph update; Euler): on the noise-free 2-DOF run it follows the shaft torque
    and its covariance stays positive definite.  (The shared update buffer once held −K₄ where I − K₄ belongs: the paper variant's
    RMSE in tools.paper went from 22 to 1,394 N·m.)"""
    m_e, m_i, u, shaft = _two_dof_run(LINEAR)
    kf = Eskf(LINEAR, EskfTuning(speed_model="point", discretisation="euler"))
    err = []
    for k in range(len(u)):
        kf.step(0.01, u[k], m_e[k], m_i[k])
        assert np.all(np.linalg.eigvalsh(kf.P) > 0)
        err.append(kf.damper_torque - shaft[k])
    peak = np.max(np.abs(shaft))
    # measured 71 N·m of 257 (Euler at 100 Hz and point speeds of interval means: the paper's
    # printed filter is no better); with the buffer bug 1,399 N·m
    assert np.sqrt(np.mean(np.square(err[50:]))) < 0.5 * peak


def test_forward_euler_is_unstable_at_50_hz_and_exact_zoh_is_not():
    a, b, g = segment_model(LINEAR, LINEAR.keq, 0.0)
    qc = np.eye(4)
    for method, unstable in (("euler", True), ("exact", False)):
        phi, _, _ = discretise(a[:4, :4], b[:4], g[:4], qc, 0.02, method)
        radius = max(abs(np.linalg.eigvals(phi)))
        assert bool(radius > 1.0 + 1e-6) == unstable, (method, radius)   # euler: 2.08


def test_paper_eq25_is_not_the_eigenfrequency_of_eq6():
    """Table 3's values: the printed eq. (25) gives 14.6 Hz, the model of eq. (6) 29.7 Hz."""
    keq, j_isg, i, j_ice = 1584.31, 0.0248, 2.1, 0.078
    printed = np.sqrt(keq / (j_ice + i * i * j_isg)) / (2 * np.pi)
    model = DrivetrainModel(keq=keq, inertia_isg=j_isg, gear_ratio=i, inertia_ice=j_ice)
    assert printed == pytest.approx(14.6, abs=0.05)
    assert model.natural_frequency_hz == pytest.approx(29.7, abs=0.05)
    assert two_dof_mode(keq, i, j_isg, j_ice)[0] == pytest.approx(model.natural_frequency_hz, rel=1e-9)


def _pipeline_run(params, model, starts=1, ts=0.01, noise=Disturbances(), idle=0.4, **pipeline):
    pipe = EcuPipeline(model=model, cycle_s=ts, **pipeline)
    events = []
    for k, s in enumerate(simulate(params, starts=starts, idle_s=idle, cycle_s=ts, disturbances=noise)):
        q = lambda v, r: float(np.round(v / r) * r)
        events += pipe.feed(Sample(s.t, ts, q(s.engine_speed_rpm, 0.125) * RAD_S_PER_RPM,
                                   q(s.isg_speed_rpm, 0.125) * RAD_S_PER_RPM, q(s.isg_torque_nm, 0.05),
                                   s.fuel_injection, k))
    return events


def test_learning_recovers_a_2dof_consistent_plant_within_half_a_percent():
    base = PlantParams()
    red = reduce_to_2dof(base.drivetrain)
    tiny = 1e-3
    # eq. 6 has no damping: the damper's C23 goes too (kept, it biases J_ISG by −0.5…−0.6 %;
    # without it, measured Keq −0.21, i −0.001, J_ISG −0.02, J_ICE +0.18 %)
    dt = replace(base.drivetrain, J1=red.inertia_ice - tiny, J2=tiny, J3=tiny, J4=tiny, J5=tiny,
                 J6=red.inertia_isg - 3 * tiny / 2.1 ** 2 - tiny, backlash_angle=1e-9,
                 K23_stage1=base.drivetrain.K23_stage2, Ce6=0.0, C12=0.1, C23=0.0, C34=0.1, C45=0.1, C56=0.1)
    truth = reduce_to_2dof(dt)
    model = DrivetrainModel(keq=truth.keq, gear_ratio=truth.gear_ratio, inertia_isg=truth.inertia_isg,
                            inertia_ice=truth.inertia_ice, backlash_angle=1e-9,
                            damper_stiffness_stage1=1600.0, damper_damping=0.0, isg_damping=0.0)
    reports = [e for e in _pipeline_run(replace(base, drivetrain=dt), model) if isinstance(e, StartReport)]
    lr = reports[0].analysis.learning
    assert lr.accepted, lr.reason
    for name in ("keq", "gear_ratio", "inertia_isg", "inertia_ice"):
        assert getattr(lr, name) == pytest.approx(getattr(truth, name), rel=0.005), name
    f_n = drivetrain_mode(dt).natural_frequency_hz
    assert lr.natural_frequency_hz == pytest.approx(f_n, rel=0.005)


def test_learning_does_not_depend_on_the_nominal_model():
    """20 % wrong nominal parameters give the same learned set as the right ones."""
    params = PlantParams()
    good = [e for e in _pipeline_run(params, DrivetrainModel()) if isinstance(e, StartReport)][0]
    # (i 20 % off too: the ECU's design-datum check on i, ecu.plausibility, is off for this one)
    bad = [e for e in _pipeline_run(params, DrivetrainModel().scaled(1.2, 1.2, 1.2, 1.2),
                                    plausibility=Plausibility(gear_ratio_tolerance=None))
           if isinstance(e, StartReport)][0]
    assert bad.analysis.learning.accepted
    # same rows; only the stage-1 weight ρ = Keq₁/Keq₂ starts from the nominal Keq (measured 4e-6)
    assert bad.analysis.learning.params() == pytest.approx(good.analysis.learning.params(), rel=1e-4)
    # the fixed 20 %-off filter is flagged, not believed: no resonance from its estimate
    assert bad.analysis.resonance.reason is not None and "invalid" in bad.analysis.resonance.reason


def test_default_start_is_characterised():
    reports = [e for e in _pipeline_run(PlantParams(), DrivetrainModel()) if isinstance(e, StartReport)]
    assert len(reports) == 1
    a = reports[0].analysis
    f_n = drivetrain_mode(PlantParams().drivetrain).natural_frequency_hz
    assert a.resonance.frequency_hz == pytest.approx(f_n, rel=0.02)
    assert a.natural_frequency_hz == pytest.approx(f_n, rel=0.01)
    assert a.analysis_time_s < 0.5      # budget is 20 ms; generous bound for a loaded machine


@pytest.mark.parametrize("scenario, reason", [
    ({"ramp_time_s": 0.05, "fuel_on_delay_s": 0.0}, "too short"),
    ({"fuel_on_delay_s": 4.0}, "did not complete"),
])
def test_bad_starts_give_no_result_and_a_reason(scenario, reason):
    params = with_scenario(PlantParams(), **scenario)
    events = _pipeline_run(params, DrivetrainModel())
    assert not [e for e in events if isinstance(e, StartReport)]
    aborted = [e for e in events if isinstance(e, StartAborted)]
    assert aborted and reason in aborted[0].reason, [a.reason for a in aborted]


def test_stall_is_detected():
    det = StartDetector(StartConfig())
    t, out = 0.0, []
    speeds = [0.0] * 20 + list(np.linspace(10, 600, 30)) + list(np.linspace(600, 20, 20))
    for n in speeds:
        out.append(det.update(t, n, 50.0, False))
        t += 0.01
    assert "begin" in out
    assert any(isinstance(o, tuple) and "stalled" in o[1] for o in out)


@pytest.mark.parametrize("seed", [8, 9])
def test_noise_and_disturbance_still_give_a_result(seed):
    """0.5 rpm speed noise and a 2 N·m ISG disturbance: the disturbance changes the true resonance
    itself (its CWT peak moves between 12.7 and 14.9 Hz over seeds), so compare with that."""
    from ecu import cwt

    params, noise = PlantParams(), Disturbances(0.5, 2.0, seed)
    reports = [e for e in _pipeline_run(params, DrivetrainModel(), noise=noise) if isinstance(e, StartReport)]
    assert reports and reports[0].analysis.resonance_found
    window = [s for s in simulate(params, starts=1, idle_s=0.4, cycle_s=0.01, disturbances=noise)
              if s.phase in ("crank", "fire")]
    true_peak = cwt.find_resonance(np.array([s.damper_torque_true for s in window]), 100.0, 15,
                                   f_min=5.0, f_max=37.0, detrend="highpass").frequency_hz
    assert reports[0].analysis.resonance.frequency_hz == pytest.approx(true_peak, rel=0.02)


def test_model_file_validation(tmp_path):
    from ecu.model import ModelError, load_model

    bad = tmp_path / "m.json"
    bad.write_text('{"keq": -1}')
    with pytest.raises(ModelError, match="keq"):
        load_model(bad)
    bad.write_text('{"keqq": 1}')
    with pytest.raises(ModelError, match="unknown key"):
        load_model(bad)
    bad.write_text("{not json")
    with pytest.raises(ModelError, match="m.json"):
        load_model(bad)
    good = tmp_path / "m.toml"
    good.write_text("keq = 1500.0\ngear_ratio = 2.0\n")
    assert load_model(good).keq == 1500.0


def test_chain_characteristic_is_continuous_and_odd():
    m = DrivetrainModel()
    segs = m.segments()
    f = lambda th: next(s * th + o for lo, hi, s, o in segs if lo <= th < hi)
    for lo, hi, _, _ in segs[:-1]:
        assert f(hi - 1e-12) == pytest.approx(f(hi), abs=1e-6)
    for th in (0.01, 0.05, 0.1, 0.3):
        assert f(-th) == pytest.approx(-f(th), abs=1e-9)
    assert f(0.01) == 0.0 and f(0.3) > 0


def test_a_speed_ratio_that_is_not_constant_is_no_gear_ratio():
    """ecu.identify: two shafts' angles differ by the chain's twist only; a wheel or a unit error
    on one of them shows as a ratio that moves between the halves of the fired samples."""
    import numpy as np
    from ecu.identify import gear_ratio_from_speeds
    t = np.arange(120) * 0.01
    engine = 140.0 + 3.0 * np.sin(2 * np.pi * 14 * t)
    motor = 2.4 * engine + 0.5 * np.cos(2 * np.pi * 14 * t)          # a twisting chain: a gear
    fired = np.ones(120, bool)
    ratio, why = gear_ratio_from_speeds(engine, motor, fired, ts=0.01)
    assert why is None and abs(ratio / 2.4 - 1) < 1e-3
    wheel = np.linspace(20.0, 40.0, 120)                               # a vehicle speeding up
    ratio, why = gear_ratio_from_speeds(engine, wheel, fired, ts=0.01)
    assert why is not None and "not constant" in why


def test_eskf_segment_bisection_equals_the_scan():
    """Eskf.segment by bisection finds the segment the scan of the bounds finds (edges, ±inf, NaN,
    numpy scalars); bounds out of order (no physical model) fall back to the scan."""
    eskf = Eskf(DrivetrainModel())
    bounds = eskf._bounds

    def scan(theta):
        return next((k for k, b in enumerate(bounds) if theta < b), len(bounds))

    rng = np.random.default_rng(3)
    span = 2.0 * max(abs(b) for b in bounds)
    thetas = [*bounds, np.nextafter(bounds[0], -1.0), np.nextafter(bounds[-1], 1.0), -np.inf, np.inf, np.nan,
              *rng.uniform(-span, span, 500), *map(np.float64, rng.uniform(-span, span, 100))]
    assert eskf._bounds_sorted
    for theta in thetas:
        assert eskf.segment(theta) == scan(theta)
    bounds = eskf._bounds = [0.1, -0.1]
    eskf._bounds_sorted = False
    assert [eskf.segment(t) for t in (0.0, -0.2, 0.2)] == [scan(t) for t in (0.0, -0.2, 0.2)] == [0, 0, 2]


def test_eskf_torques_equal_the_properties():
    """Eskf.torques() (the window row's pair) is (damper_torque, spring_torque) in every segment."""
    eskf = Eskf(DrivetrainModel())
    for theta in np.linspace(-0.5, 0.5, 101):
        eskf.reset(80.0, 240.0, float(theta))
        eskf.x[0] += 3.0
        assert eskf.torques() == (eskf.damper_torque, eskf.spring_torque)


def test_sample_init_is_the_dataclass():
    """Sample's own __init__ (all fields at once) makes what the frozen dataclass's would: equal,
    hashable, frozen, replace/asdict/fields, defaults."""
    import dataclasses
    a = Sample(1.0, 0.01, 2.0, 3.0, 4.0, None, 5)
    b = Sample(t=1.0, dt=0.01, engine_speed=2.0, isg_speed=3.0, isg_torque=4.0, fuel_injection=None, seq=5,
               resync=False, cycle=0.0)
    assert a == b and hash(a) == hash(b)
    assert [f.name for f in dataclasses.fields(a)] == list(dataclasses.asdict(a)) == list(vars(a))
    assert dataclasses.replace(a, cycle=0.01).cycle == 0.01 and a.cycle == 0.0
    with pytest.raises(dataclasses.FrozenInstanceError):
        a.t = 2.0
