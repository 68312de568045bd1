import math

import numpy as np
import pytest

from controller.errors import ConfigError
from virtual_rig.plant import CranePlant, DisturbanceConfig, RigParams
from virtual_rig.scenarios import scenario_overrides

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


# --- stick-slip rail friction ------------------------------------------------------------------

STICK = dict(friction_model="stick_slip", coulomb_friction=6.0, static_friction=12.0, stribeck_velocity=0.01)


def breakaway_current(rp: RigParams, p: CranePlant) -> float:
    """The current whose crank torque N K_t I equals F_s at the trolley (virtual work: Q_q = J F)."""
    return rp.static_friction * p.linkage.jacobian(p.state.q) / (rp.gear_ratio * rp.torque_constant)


def test_below_the_breakaway_force_the_trolley_does_not_creep_at_all():
    rp = RigParams(**STICK)
    p = CranePlant(rp)
    i = 0.97 * breakaway_current(rp, p)
    q0 = p.state.q
    for _ in range(2000):
        p.step(i, 1e-3)
        assert p.state.q == q0 and p.state.q_dot == 0.0 and p.state.stuck
    above = CranePlant(rp)
    for _ in range(200):
        above.step(1.03 * breakaway_current(rp, above), 1e-3)
    assert above.trolley_position > 0.3 + 1e-4 and not above.state.stuck


def test_the_default_rail_holds_90_percent_of_its_breakaway_force_without_creeping():
    # the `paper` rig's rail (Stribeck stick-slip, F_s = 10 N): 9 N on the trolley for 10 s moves it
    # less than 0.1 mm (Karnopp's stick: not at all), where the smooth rail creeps (test below)
    rp = RigParams(**scenario_overrides("paper")["rig"], initial_position=0.8)
    assert rp.friction_model == "stick_slip"
    p = CranePlant(rp)
    x0 = p.trolley_position
    i = 0.9 * rp.static_friction * p.linkage.jacobian(p.state.q) / (rp.gear_ratio * rp.torque_constant)
    for _ in range(10000):
        p.step(i, 1e-3)
    assert abs(p.trolley_position - x0) < 1e-4 and p.state.q_dot == 0.0


def test_a_sliding_trolley_stops_as_coulomb_says_and_then_stays_still():
    # Coulomb only (F_s = F_c), no viscous losses, a light load: the friction's work F_c d takes all of
    # the kinetic energy 1/2 (J_m N^2 + (m_x + m) J^2) q_dot^2, so it stops after d = KE / F_c exactly
    # (whatever J(q) does on the way); the time is about m_eff v0 / F_c, m_eff = J_m N^2 / J^2 + m_x + m
    # (the motor's inertia reflected through the linkage: 5 % of the distance, which 1e-5 resolves)
    rp = RigParams(**{**LOSSLESS, **STICK, "static_friction": 6.0}, load_mass=1e-6, initial_position=0.8)
    p = CranePlant(rp)
    v0 = 0.2
    J = p.linkage.jacobian(p.state.q)
    p.state.q_dot, p.state.stuck = v0 / J, False
    m_eff = rp.motor_inertia * rp.gear_ratio ** 2 / J ** 2 + rp.trolley_mass + rp.load_mass
    kinetic = 0.5 * m_eff * v0 ** 2
    k = 0
    while p.state.q_dot != 0.0:
        p.step(0.0, 1e-3)
        k += 1
        assert k < 2000
    assert k * 1e-3 == pytest.approx(m_eff * v0 / rp.coulomb_friction, rel=0.03)
    assert p.trolley_position - 0.8 == pytest.approx(kinetic / rp.coulomb_friction, rel=1e-5)
    q_rest = p.state.q
    for _ in range(2000):
        p.step(0.0, 1e-3)
        assert p.state.q == q_rest and p.state.q_dot == 0.0


def _stick_slip_cycles(physics_dt: float, seconds: float = 6.0) -> tuple[CranePlant, float, list[float]]:
    """A lossless rail but for its stick-slip friction, a load swinging 0.2 rad and a 1 Hz current
    just above breakaway: the trolley slides, stops and sticks with the load swinging, breaks away
    again. Returns the audited plant, its initial energy and the sway rate at each stop."""
    p = CranePlant(RigParams(**{**LOSSLESS, **STICK}, initial_sway=0.2, initial_position=0.8,
                             physics_dt=physics_dt), audit=True)
    e0, stops, was_stuck = p.energy(), [], p.state.stuck
    for k in range(int(seconds * 1000)):
        p.step(7.5 * math.sin(2 * math.pi * k * 1e-3), 1e-3)
        if p.state.stuck and not was_stuck:
            stops.append(p.state.theta_dot)
        was_stuck = p.state.stuck
    return p, e0, stops


def test_stick_slip_with_a_swinging_load_balances_energy_at_the_integrators_order():
    # energy now = energy at the start + the work of the motor and the rail's friction (integrated
    # alongside) - impacts. A stop that kept the friction's direction past zero velocity, zeroed the
    # velocity at the end of a sub-step or dropped the load's momentum breaks the balance at first order.
    residual, end = {}, {}
    for h in (1e-3, 5e-4, 2.5e-4):
        p, e0, stops = _stick_slip_cycles(h)
        assert len(stops) >= 8 and sum(abs(w) > 0.1 for w in stops) >= 3   # it sticks with the load swinging
        assert p.state.impact_loss < 1e-12                                 # stops located, not struck
        residual[h] = p.energy() - e0 - p.state.work + p.state.impact_loss
        end[h] = (p.state.q, p.state.theta)
    assert abs(residual[1e-3]) < 1e-5 * abs(p.state.work) + 1e-6
    for h in (1e-3, 5e-4):                                                 # RK4: error ~ h^4, 16x per halving
        assert abs(residual[h]) > 8 * abs(residual[h / 2])
    ref = _stick_slip_cycles(1.25e-4)[0].state
    err = {h: abs(end[h][0] - ref.q) + abs(end[h][1] - ref.theta) for h in end}
    assert err[1e-3] > 8 * err[5e-4] > 64 * err[2.5e-4]                    # and so does the motion itself


def test_a_trolley_halted_at_once_leaves_its_load_moving_at_the_trolleys_speed():
    # an impulse on the trolley alone (the brake here) cannot change the load's momentum: the trolley
    # at v and the load hanging still, the load goes on at v, so it swings with theta_dot = v / l
    rp = RigParams(**LOSSLESS, initial_position=0.8)
    p = CranePlant(rp)
    v = 0.3
    p.state.q_dot = v / p.linkage.jacobian(p.state.q)
    p.step(0.0, 1e-6, brake=True)
    assert p.state.theta_dot == pytest.approx(v / rp.rope_length, rel=1e-4)
    assert p.state.q_dot == 0.0


@pytest.mark.parametrize("margin", [2.0, 3.0])
def test_a_stuck_trolley_breaks_away_when_its_swinging_load_pulls_it_past_the_breakaway_force(margin):
    # stuck, the trolley feels the drive's force N K_t I / J and the rope's pull T sin(theta), T = m (g
    # cos(theta) + l theta_dot^2) (the fixed-pivot pendulum's tension); it must stay exactly still
    # while they sum below F_s and break away in the step their sum passes F_s. The load's peak pull
    # at 0.25 rad is 2.3 N: a margin of 2 N below F_s breaks away, 3 N never does.
    rp = RigParams(**{**LOSSLESS, **STICK}, initial_sway=-0.25, initial_position=0.8)
    p = CranePlant(rp)
    q0 = p.state.q
    force = rp.static_friction - margin
    current = force * p.linkage.jacobian(q0) / (rp.gear_ratio * rp.torque_constant)
    m, g, l = rp.load_mass, rp.gravity, rp.rope_length

    def pull():
        th, thd = p.state.theta, p.state.theta_dot
        return force + m * (g * math.cos(th) + l * thd ** 2) * math.sin(th)
    for k in range(3000):
        before = pull()
        p.step(current, 1e-3)
        if not p.state.stuck:                                     # broke away inside this step ...
            assert before <= rp.static_friction < pull() and p.state.q > q0, k
            assert margin == 2.0
            return
        assert p.state.q == q0 and pull() <= rp.static_friction * (1 + 1e-9), k   # ... and not before
    assert margin == 3.0


def test_a_load_swinging_on_a_stuck_trolley_has_the_fixed_pivot_period():
    # The swinging load pushes the trolley with ~m g theta = 0.5 N, far below F_s: the rail holds it and
    # the load swings at 2 pi sqrt(l/g), not at the (shorter) period of a free trolley.
    rp = RigParams(**{**LOSSLESS, **STICK}, initial_sway=0.05)
    p = CranePlant(rp)
    q0, crossings = p.state.q, []
    for k in range(20000):
        prev = p.state.theta
        p.step(0.0, 1e-3)
        assert p.state.q == q0
        if prev > 0 >= p.state.theta:
            crossings.append((k + prev / (prev - p.state.theta)) * 1e-3)
    assert np.mean(np.diff(crossings)) == pytest.approx(2 * math.pi * math.sqrt(rp.rope_length / rp.gravity), rel=0.002)


def test_after_breakaway_the_stribeck_drop_lets_the_trolley_accelerate():
    rp = RigParams(**{**LOSSLESS, **STICK})
    p = CranePlant(rp)
    i = 1.05 * breakaway_current(rp, p)
    v = []
    for _ in range(300):
        p.step(i, 1e-3)
        v.append(p.trolley_velocity)
    a_start, a_late = (v[9] - v[4]) / 5e-3, (v[299] - v[289]) / 10e-3
    # at breakaway the net force is 0.05 F_s; once friction has fallen to F_c it is 0.05 F_s + F_s - F_c
    assert a_late > 5 * a_start > 0


def test_stick_slip_settings_are_validated():
    with pytest.raises(ConfigError, match="static_friction"):
        RigParams(**{**STICK, "static_friction": 5.0})               # below the kinetic friction
    with pytest.raises(ConfigError, match="friction_velocity"):
        RigParams(static_friction=30.0, friction_velocity=0.002)       # a damper RK4 cannot integrate
    with pytest.raises(ConfigError, match="friction_model"):
        RigParams(friction_model="lugre")


@pytest.mark.parametrize("loss", ["motor_damping", "trolley_damping"])
def test_losses_act_at_the_crank_as_the_gear_and_the_linkage_reflect_them(loss):
    # A lone loss, a light load and a slow crank (J(q) ~ const): I_crank q'' = -c q', with
    # I_crank = J_m N^2 + (m_x + m) J^2 and c = N^2 D (motor shaft) or J^2 d_vx (trolley), so
    # q' decays as exp(-c t / I_crank)
    value = {"motor_damping": 0.004, "trolley_damping": 8.0}[loss]
    rp = RigParams(**{**LOSSLESS, loss: value}, load_mass=1e-6, initial_position=0.8)
    p = CranePlant(rp)
    J = p.linkage.jacobian(p.state.q)
    p.state.q_dot = 0.01
    i_crank = rp.motor_inertia * rp.gear_ratio ** 2 + (rp.trolley_mass + rp.load_mass) * J ** 2
    c = rp.gear_ratio ** 2 * value if loss == "motor_damping" else J ** 2 * value
    for _ in range(500):
        p.step(0.0, 1e-3)
    assert p.state.q_dot / 0.01 == pytest.approx(math.exp(-c * 0.5 / i_crank), rel=2e-3)


# --- the plant against an independent (Newton-Euler) derivation ---------------------------------

def test_accelerations_satisfy_newton_euler_on_random_states():
    """Not the plant's own Lagrangian: force balances written separately, with the linkage's
    x(q) differentiated numerically (eq. 12 only):
      crank:          J_m N^2 q'' = N (K_t I - T_dis) - N^2 D q' - J F_x       (massless linkage, F_x on the trolley)
      trolley + load: (m_x + m) x'' + m l (th'' cos th - th'^2 sin th) = F_x - d_vx x' - F_c tanh(x'/v_eps) + F_w
      load (eq. 2):   m l^2 th'' + m l cos th x'' + m g l sin th = l cos th F_w - c_sway th'"""
    rp = RigParams(coulomb_friction=4.0, friction_velocity=0.02, sway_damping=0.01, motor_damping=2e-4)
    p = CranePlant(rp)
    lk = p.linkage
    rng = np.random.default_rng(7)
    h = 1e-5
    for _ in range(200):
        q = rng.uniform(lk.crank_angle(0.2), lk.crank_angle(1.4))
        qd, th, thd = rng.uniform(-1, 1), rng.uniform(-0.6, 0.6), rng.uniform(-2, 2)
        cur, tdis, fw = rng.uniform(-30, 30), rng.uniform(-1, 1), rng.uniform(-3, 3)
        qdd, thdd = p._accel(q, qd, th, thd, cur, tdis, fw)
        x = lk.position
        J = (x(q + h) - x(q - h)) / (2 * h)
        Jq = (x(q + h) - 2 * x(q) + x(q - h)) / h ** 2
        xd, xdd = J * qd, J * qdd + Jq * qd * qd
        n, m, l = rp.gear_ratio, rp.load_mass, rp.rope_length
        f_x = (n * (rp.torque_constant * cur - tdis) - n * n * rp.motor_damping * qd
               - rp.motor_inertia * n * n * qdd) / J
        f_rail = -rp.trolley_damping * xd - rp.coulomb_friction * math.tanh(xd / rp.friction_velocity)
        r1 = (rp.trolley_mass + m) * xdd + m * l * (thdd * math.cos(th) - thd ** 2 * math.sin(th)) - (f_x + f_rail + fw)
        r2 = (m * l * l * thdd + m * l * math.cos(th) * xdd + m * rp.gravity * l * math.sin(th)
              - (l * math.cos(th) * fw - rp.sway_damping * thd))
        assert abs(r1) < 1e-4 * (1 + abs(f_x)) and abs(r2) < 1e-5, (r1, r2)


def test_free_trolley_sway_period_includes_the_reflected_motor_inertia():
    # Linearised about rest with the trolley free (no losses, no current): the trolley's effective
    # mass is M = m_x + J_m N^2 / J^2, and the swing frequency w^2 = (g / l) (M + m) / M.
    rp = RigParams(**LOSSLESS, initial_position=0.8, initial_sway=0.005)
    p = CranePlant(rp)
    J = p.linkage.jacobian(p.state.q)
    big_m = rp.trolley_mass + rp.motor_inertia * rp.gear_ratio ** 2 / J ** 2
    period = 2 * math.pi / math.sqrt(rp.gravity / rp.rope_length * (big_m + rp.load_mass) / big_m)
    crossings = []
    for k in range(20000):
        prev = p.state.theta
        p.step(0.0, 1e-3)
        if prev > 0 >= p.state.theta:
            crossings.append((k + prev / (prev - p.state.theta)) * 1e-3)
    assert np.mean(np.diff(crossings)) == pytest.approx(period, rel=2e-3)
    assert period < 0.95 * 2 * math.pi * math.sqrt(rp.rope_length / rp.gravity)   # and it is not the fixed-pivot one


def test_below_breakaway_the_smooth_stribeck_rail_creeps_at_the_rate_its_law_gives():
    # steady creep under a constant force F < F_s: F = d_vx v + F_k(v) tanh(v / v_eps), solved here by bisection
    rp = RigParams(**{**LOSSLESS, "trolley_damping": 3.0, "coulomb_friction": 6.0}, static_friction=10.0,
                   stribeck_velocity=0.03, friction_velocity=0.002, load_mass=1e-6, initial_position=0.8)
    p = CranePlant(rp)
    J = p.linkage.jacobian(p.state.q)
    force = 5.0
    i = force * J / (rp.gear_ratio * rp.torque_constant)
    for _ in range(1000):
        p.step(i, 1e-3)

    def law(v):
        fk = rp.coulomb_friction + (rp.static_friction - rp.coulomb_friction) * math.exp(-(v / rp.stribeck_velocity) ** 2)
        return rp.trolley_damping * v + fk * math.tanh(v / rp.friction_velocity) - force
    lo, hi = 0.0, 0.01
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if law(mid) < 0 else (lo, mid)
    assert 1e-4 < lo < rp.friction_velocity                     # a creep, inside the stick band
    assert p.trolley_velocity == pytest.approx(lo, rel=0.02)
