import math

import numpy as np
import pytest

from controller.config import NominalParams, TrajectoryConfig
from controller.trajectory import Trajectory

CFG = TrajectoryConfig()
TR = Trajectory(CFG)


def test_lspb_distance_timing_and_peak_velocity():
    assert CFG.t_travel == pytest.approx(5.4)
    assert CFG.distance == pytest.approx(1.08)
    assert TR.lspb(0.5) == (0.3, 0.0, 0.0)
    x_end, v_end, a_end = TR.lspb(5.4)
    assert x_end == pytest.approx(1.38) and v_end == pytest.approx(0.0, abs=1e-12)
    assert TR.lspb(3.0)[1] == pytest.approx(0.4)
    assert TR.a_up == pytest.approx(0.4 / 1.7)   # 0.235 m/s^2 (Table I prints 0.23)
    assert TR.lspb(14.0) == (pytest.approx(1.38), 0.0, 0.0)


def test_position_and_velocity_are_continuous_and_consistent():
    t = np.arange(0.0, 15.0, 1e-4)
    x, v, a = np.array([TR.lspb(s) for s in t]).T
    assert np.max(np.abs(np.diff(x))) < 0.4 * 1e-4 * 1.01      # no jumps in position
    assert np.max(np.abs(np.diff(v))) < 0.24 * 1e-4 * 1.01     # no jumps in velocity
    # velocity is the derivative of position, acceleration of velocity (away from the blend corners)
    assert np.allclose(np.gradient(x, t)[5:-5], v[5:-5], atol=1e-4)
    assert np.trapezoid(a, t) == pytest.approx(0.0, abs=1e-3)


def test_sway_reference_solves_eq2_and_is_zero_in_arrival():
    n = NominalParams()
    h = 1e-3
    for t in np.arange(1.2, 5.3, 0.37):
        r0, r1, r2 = TR.sample(t - h), TR.sample(t), TR.sample(t + h)
        thdd = (r2.sway - 2 * r1.sway + r0.sway) / h ** 2
        residual = n.rope_length * thdd + math.cos(r1.sway) * r1.acceleration + n.gravity * math.sin(r1.sway)
        assert abs(residual) < 2e-3 * n.gravity * 0.03 + 1e-3
        assert (r2.sway - r0.sway) / (2 * h) == pytest.approx(r1.sway_rate, abs=1e-4)
    # accelerating forward swings the load backwards (eq. 2 sign)
    assert TR.sample(1.3).sway < 0
    assert TR.sample(6.0).sway == 0.0 and TR.sample(6.0).sway_rate == 0.0


def test_asymmetric_ramps_still_arrive_at_rest_at_the_end_position():
    cfg = TrajectoryConfig(t_ramp_up=1.0, t_ramp_down=2.5, duration=15.0)
    tr = Trajectory(cfg)
    # area under the trapezoid: v_max (t_up / 2 + t_cruise + t_down / 2), reached at t0 + t_up + t_cruise + t_down
    t_end = cfg.t0 + 1.0 + cfg.t_cruise + 2.5
    x, v, a = tr.lspb(t_end - 1e-9)
    assert x == pytest.approx(cfg.start_position + cfg.v_max * (0.5 + cfg.t_cruise + 1.25), abs=1e-9)
    assert v == pytest.approx(0.0, abs=1e-8) and a == pytest.approx(-cfg.v_max / 2.5)
    t = np.arange(0.0, 15.0, 1e-4)
    xs = np.array([tr.lspb(s)[0] for s in t])
    assert np.max(np.abs(np.diff(xs))) < cfg.v_max * 1e-4 * 1.01            # no jump where the ramp ends
