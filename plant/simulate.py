"""Engine start-up simulation (section 2.1 / Fig. 5) with sensors, noise and disturbance.

Pure numerics, no I/O: `simulate()` yields one `Sample` per output cycle.

Per start: the ISG's speed controller (feed-forward + PI on its own speed) cranks the unfired
engine along a smooth reference to the idle speed in `ramp_time_s`, passing the 2nd-order
critical speed (≈436 rpm).  Compression torque pulsates at the 2nd (and 4th) order of the crank
angle.  `fuel_on_delay_s` after the ramp, injection starts: the gas torque (mean from an idle
governor, 2nd-order pulsation) takes over and the ISG torque fades to zero over
`isg_release_time_s`.  After `idle_s` at idle the engine is stopped (fuel off, the ISG brakes it
along a reference ramp), rests, and the next start begins.

Sensors behave like real ones: a reported speed is the mean over the last cycle (tooth /
resolver timing: Δφ/T), the reported ISG torque is the mean applied torque over the cycle;
optional Gaussian speed noise; an optional unmeasured ISG torque disturbance (Fig. 11a) acts on
the rotor but is not in the reported torque.  Quantisation to the DBC resolution happens in the
CAN encoding.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from .integrator import Integrator
from .model import damper_torque, reduce_to_2dof
from .params import PlantParams
from .wear import Wear

RPM_PER_RAD_S = 60.0 / (2.0 * math.pi)
DEFAULT_STEP_S = 0.0005


@dataclass(frozen=True)
class Sample:
    """One output cycle; speeds are means over the cycle ending at `t`."""

    t: float                    # s, simulated time at the end of the cycle
    engine_speed_rpm: float
    isg_speed_rpm: float
    isg_torque_nm: float        # mean applied ISG torque over the cycle (as reported)
    fuel_injection: bool
    damper_torque_true: float   # N·m at t: damper spring + viscous torque
    engine_torque_true: float   # N·m at t: combustion/compression/drag torque on J1
    damper_twist_true: float    # rad at t: φ2 − φ3
    start_id: int               # starts begun so far
    phase: str                  # rest | crank | fire | idle | stop


@dataclass(frozen=True)
class Disturbances:
    """Sensor noise and an unmeasured ISG torque (Fig. 11).

    speed_noise_model "angle" (default): a tooth-timing / resolver sensor measures angles; its
    error is a jitter of the angle at each interval edge, so the reported mean speed
    (Δφ + e_k − e_{k−1})/T has σ = speed_noise_rpm while the angle error stays bounded.  "white":
    independent noise on each speed reading (as the paper adds it), whose integral — the angle —
    random-walks: ~0.007 rad after 0.5 s at 1 rpm σ and 100 Hz, as large as the damper twist
    signal itself."""
    speed_noise_rpm: float = 0.0       # σ of the noise on both speed readings
    isg_disturbance_nm: float = 0.0    # σ of an unmeasured ISG torque disturbance (Fig. 11a)
    seed: int = 0
    speed_noise_model: str = "angle"   # angle | white

    def __post_init__(self):
        if self.speed_noise_model not in ("angle", "white"):
            raise ValueError("speed_noise_model must be 'angle' or 'white'")


def _smoothstep(x: float) -> tuple[float, float]:
    """s(x) = 3x² − 2x³ on [0, 1] and its derivative."""
    if x <= 0.0:
        return 0.0, 0.0
    if x >= 1.0:
        return 1.0, 0.0
    return x * x * (3.0 - 2.0 * x), 6.0 * x * (1.0 - x)


class StartupScenario:
    """Engine and ISG torques for the start / idle / stop sequence (engine-side rad/s)."""

    def __init__(self, params: PlantParams, idle_s: float):
        self.sc = params.scenario
        self.dt = params.drivetrain
        red = reduce_to_2dof(self.dt)
        self.inertia_total = red.inertia_ice + red.gear_ratio ** 2 * red.inertia_isg
        self.omega_idle = self.sc.idle_speed_rpm / RPM_PER_RAD_S
        self.idle_s = idle_s
        sc = self.sc
        self.t_fuel = sc.ramp_time_s + sc.fuel_on_delay_s
        self.t_stop = self.t_fuel + max(sc.settle_time_s, sc.isg_release_time_s) + idle_s
        self.duration = self.t_stop + sc.stop_time_s + sc.rest_time_s
        self.reset()

    def reset(self) -> None:
        self.isg_integral = 0.0
        self.idle_integral = 0.0
        self.isg_applied = 0.0

    def phase(self, t: float) -> str:
        if t < self.sc.ramp_time_s + self.sc.fuel_on_delay_s:
            return "crank"
        if t < self.t_fuel + self.sc.settle_time_s:
            return "fire"
        if t < self.t_stop:
            return "idle"
        if t < self.t_stop + self.sc.stop_time_s:
            return "stop"
        return "rest"

    def _reference(self, t: float) -> tuple[float, float]:
        sc = self.sc
        if t < self.t_stop:
            s, ds = _smoothstep(t / sc.ramp_time_s)
            return self.omega_idle * s, self.omega_idle * ds / sc.ramp_time_s
        s, ds = _smoothstep((t - self.t_stop) / sc.stop_time_s)
        return self.omega_idle * (1.0 - s), -self.omega_idle * ds / sc.stop_time_s

    def torques(self, t: float, h: float, crank_angle: float, engine_speed: float,
                isg_speed: float) -> tuple[float, float, bool]:
        """(T_ICE, T_ISG applied, fuel on) for the step starting at t (t from start begin)."""
        sc = self.sc
        i = self.dt.gear_ratio
        fuel = self.t_fuel <= t < self.t_stop
        # ISG authority: full while cranking and stopping, fading out after fuel on
        if t < self.t_fuel:
            authority = 1.0
        elif t < self.t_stop:
            authority = 1.0 - _smoothstep((t - self.t_fuel) / sc.isg_release_time_s)[0]
        elif t < self.t_stop + sc.stop_time_s:
            authority = 1.0
        else:
            authority = 0.0
        ref, dref = self._reference(t)
        drag_est = sc.drag_torque_nm if ref > 1.0 else 0.0
        if t >= self.t_stop:
            drag_est = -drag_est * 0.5           # engine drag helps braking
        error = ref - isg_speed / i
        if authority > 0.0:
            self.isg_integral += error * h
        command = authority * (self.inertia_total * dref + drag_est + sc.isg_speed_kp * error
                               + sc.isg_speed_ki * self.isg_integral) / i
        command = max(-sc.isg_torque_limit_nm, min(sc.isg_torque_limit_nm, command))
        lag = h / (sc.isg_torque_lag_s + h)
        self.isg_applied += lag * (command - self.isg_applied)

        # engine: drag, compression (2nd + 4th order of crank angle), firing
        drag = -(sc.drag_torque_nm * math.tanh(engine_speed / 2.0) + sc.drag_viscous_nms * engine_speed)
        gas = -(sc.compression_amplitude_nm * math.sin(2.0 * crank_angle)
                + sc.compression_4th_nm * math.sin(4.0 * crank_angle))
        if fuel:
            rise = _smoothstep((t - self.t_fuel) / sc.firing_rise_time_s)[0]
            idle_error = self.omega_idle - engine_speed
            self.idle_integral += idle_error * h * rise
            mean = sc.drag_torque_nm + sc.idle_kp * idle_error + sc.idle_ki * self.idle_integral
            gas += rise * (max(0.0, mean) + sc.firing_pulsation_nm * math.sin(2.0 * crank_angle + 0.6))
        return drag + gas, self.isg_applied, fuel


def simulate(params: PlantParams, starts: int = 1, idle_s: float = 1.0, cycle_s: float = 0.01,
             step_s: float = DEFAULT_STEP_S, disturbances: Disturbances = Disturbances(),
             initial_rest_s: float | None = None, wear: Wear | None = None):
    """Yield a `Sample` every `cycle_s` through `starts` engine starts (deterministic per seed).

    `wear` (plant.wear): the drivetrain of the run's j-th start (j = 1, 2, …) is
    `wear.drivetrain(params.drivetrain, wear.first_start + j − 1)`, set as the start begins (the
    state carries over; the engine is at rest then)."""
    n_sub = round(cycle_s / step_s)
    if n_sub < 1 or abs(n_sub * step_s - cycle_s) > 1e-9 * cycle_s:
        raise ValueError(f"cycle {cycle_s} s is not a multiple of the step {step_s} s")
    dt = params.drivetrain
    sc = params.scenario
    integ = Integrator(dt, step_s)
    scenario = StartupScenario(params, idle_s)
    rng = np.random.default_rng(disturbances.seed)
    # ISG disturbance: first-order low-passed white noise (20 Hz corner), σ = isg_disturbance_nm
    dist_alpha = math.exp(-2 * math.pi * 20.0 * step_s)
    dist_gain = disturbances.isg_disturbance_nm * math.sqrt(1 - dist_alpha ** 2)
    dist_state = 0.0

    # at rest, unloaded: every joint untwisted, motor side turned i times the engine side
    angles = np.full(6, sc.initial_crank_angle_rad)
    angles[4:] *= dt.gear_ratio
    integ.set_state(angles, np.zeros(6))
    rest0 = sc.rest_time_s if initial_rest_s is None else initial_rest_s
    t = 0.0
    k = 0
    start_id = 0
    start_t0 = None
    x = integ.x
    prev_angle_engine, prev_angle_isg = x[0], x[5]
    torque_sum = 0.0
    angle_error = np.zeros(2)      # rpm-equivalent angle jitter of the last interval edge
    while True:
        if start_t0 is None and t >= rest0 - 1e-12:
            if start_id >= starts:
                return
            start_id += 1
            start_t0 = t
            if wear is not None and wear.changes:
                worn = wear.drivetrain(params.drivetrain, wear.first_start + start_id - 1)
                if worn != dt:
                    dt, state = worn, integ.v.copy()
                    integ = Integrator(dt, step_s)
                    integ.v[:] = state
                    scenario = StartupScenario(replace(params, drivetrain=dt), idle_s)
                    x = integ.x
            scenario.reset()
        tau = t - start_t0 if start_t0 is not None else None
        engine_torque, isg_torque, fuel = 0.0, 0.0, False
        if tau is not None:
            engine_torque, isg_torque, fuel = scenario.torques(
                tau, step_s, x[0] + 0.5 * step_s * x[6], x[6], x[11])
        else:   # at rest: drag only (engine may still settle)
            engine_torque = -(sc.drag_torque_nm * math.tanh(x[6] / 2.0))
        if dist_gain:
            dist_state = dist_alpha * dist_state + dist_gain * rng.standard_normal()
        integ.step(engine_torque, isg_torque + dist_state)
        torque_sum += isg_torque
        k += 1
        t = k * step_s
        if k % n_sub:
            continue
        x = integ.x
        engine_speed = (x[0] - prev_angle_engine) / cycle_s * RPM_PER_RAD_S
        isg_speed = (x[5] - prev_angle_isg) / cycle_s * RPM_PER_RAD_S
        prev_angle_engine, prev_angle_isg = x[0], x[5]
        if disturbances.speed_noise_rpm:
            sigma = disturbances.speed_noise_rpm
            if disturbances.speed_noise_model == "white":
                engine_speed += sigma * rng.standard_normal()
                isg_speed += sigma * rng.standard_normal()
            else:   # angle jitter at the interval edges: e_k − e_{k−1}, σ_speed = √2·σ_e
                e_new = sigma / math.sqrt(2.0) * rng.standard_normal(2)
                engine_speed += e_new[0] - angle_error[0]
                isg_speed += e_new[1] - angle_error[1]
                angle_error = e_new
        twist = x[1] - x[2]
        phase = scenario.phase(tau) if tau is not None else "rest"
        yield Sample(
            t=t, engine_speed_rpm=engine_speed, isg_speed_rpm=isg_speed,
            isg_torque_nm=torque_sum / n_sub, fuel_injection=fuel,
            damper_torque_true=damper_torque(dt, twist) + dt.C23 * (x[7] - x[8]),
            engine_torque_true=engine_torque, damper_twist_true=twist,
            start_id=start_id, phase=phase)
        torque_sum = 0.0
        if tau is not None and tau >= scenario.duration - 1e-9:
            start_t0 = None
            rest0 = t   # next start begins now (rest already included in the duration)
        x = integ.x
