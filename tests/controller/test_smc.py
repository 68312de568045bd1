import math

import pytest

from controller.base import Measurement
from controller.cases import make_controller
from controller.config import ControllerConfig, SmcGains
from controller.errors import ConfigError
from controller.smc import AntiSwaySMC
from controller.trajectory import Reference

CFG = ControllerConfig()
N = CFG.nominal


RAD_PER_COUNT = 2 * math.pi / (16384 * 50)      # the default encoder: measurements come quantised


def quantised(q):
    return round(q / RAD_PER_COUNT) * RAD_PER_COUNT


def test_sliding_law_on_hand_computed_inputs():
    c = AntiSwaySMC(CFG)
    q = quantised(0.5)
    x, J = c.linkage.position(q), c.linkage.jacobian(q)
    ref = Reference(position=x - 0.01, velocity=0.0, acceleration=0.1, sway=0.002, sway_rate=0.0)
    out = c.step(Measurement(quantised(0.5), 0.005), ref, 0.001)
    g = CFG.smc
    e, eth = 0.01, 0.003
    s = g.c_x * e + 0.0 + g.k_i * e * 0.001 - g.c_theta * eth          # first step: velocity estimate 0
    acc = 0.1 - g.eta_x * s / (abs(s) + g.delta) - g.k_x * s
    i = (N.inertia * acc / J) / (N.torque_constant * N.torque_gear_ratio)
    assert out.sliding == pytest.approx(s, rel=1e-9)
    assert out.accel_ref == pytest.approx(acc, rel=1e-9)
    assert out.current_cmd == pytest.approx(i, rel=1e-9)
    assert not out.saturated


def test_case2_doubles_the_switching_gain_only():
    c1, c2 = make_controller(1), make_controller(2)
    ref = Reference(0.4, 0, 0, 0, 0)
    m = Measurement(quantised(0.3), 0.0)
    a1, a2 = c1.step(m, ref, 1e-3), c2.step(m, ref, 1e-3)
    s = a1.sliding
    assert a2.sliding == s
    sgn = s / (abs(s) + CFG.smc.delta)
    assert (a2.accel_ref - a1.accel_ref) == pytest.approx(-CFG.smc.eta_x * sgn, rel=1e-9)


def test_current_saturates_at_the_limit():
    c = AntiSwaySMC(ControllerConfig(current_limit=5.0))
    out = c.step(Measurement(quantised(0.3), 0.0), Reference(1.0, 0, 0, 0, 0), 1e-3)
    assert out.current_cmd == 5.0 and out.saturated


def test_anti_sway_term_damps_the_pendulum():
    """On the sliding surface with the trolley free, -c_theta e_theta must remove swing energy (notes 5)."""
    l, g = N.rope_length, N.gravity
    for c_theta, expect_decay in ((CFG.smc.c_theta, True), (-CFG.smc.c_theta, False)):
        th, thd, dt = 0.05, 0.0, 1e-3
        e = 0.0
        for _ in range(5000):
            # s = c_x e + e_dot - c_theta theta = 0  ->  e_dot = c_theta theta - c_x e
            ed = c_theta * th - CFG.smc.c_x * e
            xdd = c_theta * thd - CFG.smc.c_x * ed
            thdd = -(math.cos(th) * xdd + g * math.sin(th)) / l            # eq. (2)
            thd += thdd * dt
            th += thd * dt
            e += ed * dt
        energy = 0.5 * l * l * thd ** 2 + g * l * (1 - math.cos(th))
        start = g * l * (1 - math.cos(0.05))
        assert (energy < 0.01 * start) == expect_decay


def test_unknown_case_and_bad_gain_are_refused():
    with pytest.raises(ConfigError, match="case = 99"):
        make_controller(99)
    with pytest.raises(ConfigError, match="eta_x"):
        SmcGains(eta_x=-1.0)


def test_reset_restores_initial_behaviour():
    c = make_controller(5)
    ref = Reference(0.35, 0.0, 0.0, 0.0, 0.0)
    seq = [Measurement(quantised(0.1 + 1e-4 * k), 1e-4 * k) for k in range(50)]
    first = [c.step(m, ref, 1e-3) for m in seq]
    c.reset()
    second = [c.step(m, ref, 1e-3) for m in seq]
    assert first == second
