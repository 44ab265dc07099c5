"""The gear ratio from the speeds (ecu.identify.kinematic_ratio) and the two-sender rule that
switches it on (tools.replay.two_senders).  Pure functions, synthetic signals."""
import math
from types import SimpleNamespace

import numpy as np

from ecu.identify import kinematic_ratio
from ecu.resample import Grid
from tools.replay import two_senders

TS, I, KEQ, J_ISG, LASH = 0.01, 2.4, 600.0, 0.02, 0.0175


def fired_window(lash: float, seed: int = 1):
    """0.6 s fired after 0.5 s of crank: the engine at ~84 rad/s with a firing ripple, the ISG
    torque ramping from +35 to −9 N·m (the shaft torque crosses zero once), the ISG angle
    a_I = i·(a_E − T_shf/Keq − flank·θg); interval means of both speeds, with a little noise."""
    rng = np.random.default_rng(seed)
    n = 110
    t = np.arange(n) * TS
    fired = t >= 0.5
    w_e = 84.0 * np.minimum(t / 0.5, 1.0) + 3.0 * np.sin(2 * math.pi * 27 * t)
    u = np.where(fired, np.interp(t, [0.5, 0.8, 1.1], [35.0, -9.0, -9.0]), 35.0)
    a_e = np.cumsum(w_e) * TS
    shaft = I * (J_ISG * I * np.gradient(w_e, TS) - u)      # the chain nearly rigid: ω̇_ISG ≈ i·ω̇_ICE
    a_i = I * (a_e - shaft / KEQ - np.sign(shaft) * lash)
    m_e = np.diff(np.r_[0.0, a_e]) / TS + rng.normal(0, 0.01, n)
    m_i = np.diff(np.r_[0.0, a_i]) / TS + rng.normal(0, 0.01, n)
    return m_e, m_i, u, fired


def test_the_ratio_of_the_angles_is_corrected_for_the_twist_and_the_flank():
    m_e, m_i, u, fired = fired_window(LASH)
    lost = np.zeros(len(m_e), bool)
    plain = m_i[fired].sum() / m_e[fired].sum()
    ratio, sigma = kinematic_ratio(m_e, m_i, u, fired, lost, TS, J_ISG, I, backlash=True)
    assert abs(plain / I - 1) > 5e-4                      # the twist and the flank: 0.07 %
    assert abs(ratio / I - 1) < 2e-4 and 0 < sigma < 5e-3, (ratio, sigma)


def test_too_few_fired_samples_give_no_ratio():
    m_e, m_i, u, fired = fired_window(0.0)
    few = fired & (np.arange(len(fired)) < 60)
    assert kinematic_ratio(m_e, m_i, u, few, np.zeros(len(m_e), bool), TS, J_ISG, I) == (None, None)


def test_two_senders_by_their_sample_instants():
    msg = lambda name: SimpleNamespace(name=name)
    grid = lambda t0, period=0.01: Grid(t0, period, np.arange(3), 0.0)
    g = grid(0.0)
    assert not two_senders(msg("A"), msg("A"), g, grid(0.003))          # one message
    assert not two_senders(msg("A"), msg("B"), g, grid(0.01 + 2e-5))     # the same instants
    assert two_senders(msg("A"), msg("B"), g, grid(0.003))               # another phase
    assert two_senders(msg("A"), msg("B"), g, grid(0.0, 0.005))          # another period
