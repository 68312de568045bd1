import math

import numpy as np
import pytest

from controller.errors import ConfigError
from virtual_rig.plant import CranePlant, DisturbanceConfig, RigParams

LOSSLESS = dict(trolley_damping=0.0, coulomb_friction=0.0, sway_damping=0.0, motor_damping=0.0)


def test_undamped_plant_conserves_energy():
    p = CranePlant(RigParams(**LOSSLESS, initial_sway=0.3, initial_position=0.8))
    p.state.q_dot = 0.03  # trolley moving and load swinging: the coupled, nonlinear case
    e0 = p.energy()
    worst = 0.0
    for _ in range(10000):  # 10 s at 1 kHz with the default integrator step
        p.step(0.0, 1e-3)
        worst = max(worst, abs(p.energy() - e0) / e0)
        assert not p.state.at_stop
    assert worst < 1e-6


def test_damping_removes_energy():
    p = CranePlant(RigParams(initial_sway=0.2))
    e0 = p.energy()
    for _ in range(3000):
        p.step(0.0, 1e-3)
    assert p.energy() < e0


def test_small_oscillation_period_with_trolley_held():
    # A huge motor inertia holds the trolley; the load swings at 2 pi sqrt(l/g).
    rp = RigParams(**LOSSLESS, motor_inertia=1e9, initial_sway=0.01)
    p = CranePlant(rp)
    dt, crossings = 1e-3, []
    for k in range(20000):
        prev = p.state.theta
        p.step(0.0, dt)
        if prev > 0 >= p.state.theta:                      # downward zero crossing, interpolated
            f = prev / (prev - p.state.theta)
            crossings.append((k + f) * dt)
    period = np.mean(np.diff(crossings))
    assert period == pytest.approx(2 * math.pi * math.sqrt(rp.rope_length / rp.gravity), rel=0.005)


def test_motor_torque_accelerates_the_trolley_as_newton_says():
    rp = RigParams(**LOSSLESS)
    p = CranePlant(rp)
    J = p.linkage.jacobian(p.state.q)
    i = 2.0
    p.step(i, 1e-3)
    # From rest with the load hanging: M11 q'' + M12 th'' = N K_t I, m l^2 th'' + M12 q'' = 0
    n = rp.gear_ratio
    m11 = rp.motor_inertia * n * n + (rp.trolley_mass + rp.load_mass) * J * J
    m12 = rp.load_mass * rp.rope_length * J
    qdd = n * rp.torque_constant * i / (m11 - m12 ** 2 / (rp.load_mass * rp.rope_length ** 2))
    assert p.state.q_dot / 1e-3 == pytest.approx(qdd, rel=1e-3)
    assert p.state.theta_dot < 0           # the load lags behind (eq. 2)


def test_end_stop_holds_the_trolley_in_travel():
    p = CranePlant(RigParams(initial_position=1.45))
    for _ in range(3000):
        p.step(20.0, 1e-3)
    assert p.trolley_position == pytest.approx(1.5, abs=1e-9)
    assert p.state.at_stop


def test_disturbances_act_on_the_plant():
    base = CranePlant(RigParams())
    dis = CranePlant(RigParams(), DisturbanceConfig(actuator_torque=0.2))
    wind = CranePlant(RigParams(), DisturbanceConfig(wind="step", wind_force=2.0))
    for p in (base, dis, wind):
        for _ in range(500):
            p.step(0.0, 1e-3)
    assert base.state.q == pytest.approx(dis.linkage.crank_angle(0.3))
    assert dis.state.q < base.state.q              # drag torque pushes the trolley back
    assert wind.state.theta > 0.0                  # wind in +x swings the load forward


def test_noise_wind_is_reproducible_after_reset():
    p = CranePlant(RigParams(), DisturbanceConfig(wind="noise", wind_force=1.0, seed=7))
    a = [p.step(0.0, 1e-3).theta for _ in range(200)]
    p.reset()
    b = [p.step(0.0, 1e-3).theta for _ in range(200)]
    assert a == b and max(map(abs, a)) > 0


@pytest.mark.parametrize("kw, field", [
    (dict(load_mass=-1.0), "load_mass"),
    (dict(l1=0.9, l2=0.8), "l2"),
    (dict(travel_max=1.6), "travel"),
    (dict(physics_dt=0.01), "physics_dt"),
    (dict(trolley_damping=float("nan")), "trolley_damping"),
])
def test_bad_parameters_name_the_field(kw, field):
    with pytest.raises(ConfigError, match=field):
        RigParams(**kw)


def test_unknown_wind_model_is_refused():
    with pytest.raises(ConfigError, match="wind"):
        DisturbanceConfig(wind="hurricane")
