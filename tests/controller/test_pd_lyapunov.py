import math

import numpy as np
import pytest

from controller.base import Measurement
from controller.cases import make_controller
from controller.config import ControllerConfig
from controller.trajectory import Reference

CFG = ControllerConfig()
RAD_PER_COUNT = 2 * math.pi / (16384 * 50)      # the default encoder: measurements come quantised


def test_pd_law_on_hand_computed_inputs():
    c = make_controller(3)
    cnt = round(0.4 / RAD_PER_COUNT)
    q = cnt * RAD_PER_COUNT
    x, J = c.linkage.position(q), c.linkage.jacobian(q)
    ref = Reference(x + 0.02, 0.0, 0.05, 0.0, 0.0)
    out = c.step(Measurement(q, 0.01), ref, 1e-3)
    g = CFG.pd
    acc = 0.05 - g.k_p * (-0.02) - g.k_d * (0.0 - g.k_theta * math.sin(0.01))
    assert out.accel_ref == pytest.approx(acc, rel=1e-9)
    assert out.current_cmd == pytest.approx(CFG.nominal.inertia * acc / J / CFG.nominal.torque_per_amp, rel=1e-9)


def linear_closed_loop(k_p, k_d, k_theta, l=0.64, g=9.807):
    # states (e, e_dot, theta, theta_dot); x'' = -k_p e - k_d (e_dot - k_theta theta); l theta'' = -g theta - x''
    a = np.array([[0, 1, 0, 0],
                  [-k_p, -k_d, k_d * k_theta, 0],
                  [0, 0, 0, 1],
                  [k_p / l, k_d / l, -(g + k_d * k_theta) / l, 0]], float)
    return np.linalg.eigvals(a)


def test_default_gains_are_stable_and_damp_the_sway():
    g = CFG.pd
    ev = linear_closed_loop(g.k_p, g.k_d, g.k_theta)
    assert ev.real.max() < -0.3                                       # every mode decays
    assert linear_closed_loop(g.k_p, g.k_d, 0.0).real.max() > -1e-9   # without the anti-sway term the swing does not
