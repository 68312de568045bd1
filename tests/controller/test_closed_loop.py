"""The controllers closed around the plant, judged by what the physics says should happen (swing
energy, convergence rates, the model-following reference), not by restating their formulas.
Each test also runs the variant without the term under test, to show that term is what does it."""
import math
from dataclasses import replace

import numpy as np
import pytest

from controller.base import Measurement
from controller.cases import make_controller
from controller.config import ControllerConfig
from controller.trajectory import Reference
from hil.config import load_config
from hil.offline.simulate import run_offline
from virtual_rig.plant import CranePlant, RigParams

DT = 1e-3


def swing_energy(p: CranePlant) -> float:
    s, r = p.state, p.p
    return 0.5 * r.load_mass * r.rope_length ** 2 * s.theta_dot ** 2 + r.load_mass * r.gravity * r.rope_length * (
        1 - math.cos(s.theta))


def hold_still(case: int, cfg: ControllerConfig, sway_deg: float = 5.0, seconds: float = 10.0) -> float:
    """The trolley told to stay where it is while the load swings: swing energy at the end / at the start."""
    plant = CranePlant(RigParams(initial_position=0.8, initial_sway=math.radians(sway_deg)))
    ctrl = make_controller(case, cfg)
    ref = Reference(plant.trolley_position, 0.0, 0.0, 0.0, 0.0)
    e0 = swing_energy(plant)
    for _ in range(int(seconds / DT)):
        out = ctrl.step(Measurement(plant.state.q, plant.state.theta), ref, DT)
        plant.step(out.current_cmd, DT)
    return swing_energy(plant) / e0


@pytest.mark.parametrize("case", [1, 3, 4, 5, 6, 7])
def test_the_anti_sway_term_takes_the_swing_energy_out(case):
    # the rig has no sway damping: only the controller can remove the energy of a 5 deg swing
    cfg = ControllerConfig()
    assert hold_still(case, cfg) < 0.05
    off = replace(cfg, pd=replace(cfg.pd, k_theta=0.0)) if case == 3 else replace(cfg, smc=replace(cfg.smc, c_theta=0.0))
    assert hold_still(case, off) > 0.5                 # without it the load keeps swinging


def test_the_sliding_integral_removes_a_constant_error_at_the_rate_k_i_over_c_x():
    # A drag within the switching authority leaves a small constant s; on s = const the integral
    # makes c_x e + k_i int(e) = const, so e decays as exp(-k_i t / c_x) (60 s for Table I's gains).
    base = {"scenario": "nominal", "disturbances": {"actuator_torque": 0.4, "actuator_torque_start": 1.0},
            "trajectory": {"duration": 180.0}}
    cfg = load_config(None, base)
    e = run_offline(cfg, 1).data["position_error"]
    g = cfg.controller.smc
    ratio = e[180_000] / e[20_000]
    assert abs(e[20_000]) > 5e-4
    assert ratio == pytest.approx(math.exp(-160.0 * g.k_i / g.c_x), rel=0.5)
    e_no_i = run_offline(load_config(None, {**base, "controller": {"smc": {"k_i": 0.0}}}), 1).data["position_error"]
    assert abs(e_no_i[180_000] / e_no_i[20_000]) > 0.8      # without it the error stays


@pytest.mark.parametrize("case", [3, 4, 5])
def test_on_the_nominal_rig_the_load_follows_the_model_following_sway_reference(case):
    # The reference solves eq. (2) along x_cmd, so a trolley that tracks x_cmd leaves theta = theta_cmd
    # up to the model's mismatch (reflected motor inertia, sensor quantisation): a controller that
    # fought the reference's swing would track neither.
    d = run_offline(load_config(None, {"scenario": "nominal"}), case).data
    t = d["time"]
    travel = (t >= 1.0) & (t <= 5.4)
    dev = np.degrees(np.abs(d["sway_angle"][travel] - d["sway_angle_cmd"][travel])).max()
    assert np.degrees(np.abs(d["sway_angle_cmd"][travel])).max() > 2.5     # a reference worth following
    assert dev < 1.0
    assert np.abs(d["position_error"][travel]).max() < 0.005


def test_super_twisting_tracks_like_case_5_with_a_continuous_current():
    # case 6 (second-order sliding mode + DOB): the disturbance the paper's case 1 fails on is rejected,
    # and the current does not switch at the control rate as case 4's does
    cfg = load_config()
    m3, m4, m5, m6 = (run_offline(cfg, c).metrics for c in (3, 4, 5, 6))
    assert abs(m6.steady_state_error) < 0.001 and abs(m6.max_overshoot) < 2 * abs(m5.max_overshoot)
    assert m6.current_total_variation < 0.2 * m4.current_total_variation
    assert m6.saturation_share < 0.01 < m4.saturation_share
    # and it damps the arrival swing: below the PD's and the sweep's 0.2 deg pass limit (measured 0.12),
    # though not into the 0.05 deg settling band within the run, which cases 4 and 5 reach by 9.6 s
    assert m6.sway_peak_to_peak < min(0.2, 0.5 * m3.sway_peak_to_peak)
    assert m5.sway_settling_time < 10.0 and not m6.sway_settling_time < 10.0


def super_twisting_integral(overrides: dict) -> tuple[float, float]:
    """Case 6 on `paper` with overrides: (max |v| [m/s^2] of its super-twisting integral, saturated share)."""
    from controller.trajectory import Trajectory
    cfg = load_config(None, overrides)
    plant, ctrl = CranePlant(cfg.rig, cfg.disturbances), make_controller(6, cfg.controller)
    traj = Trajectory(cfg.trajectory, cfg.controller.nominal)
    v, sat = 0.0, 0
    for k in range(cfg.n_steps + 1):
        out = ctrl.step(Measurement(plant.state.q, plant.state.theta), traj.sample(k * cfg.dt), cfg.dt)
        v, sat = max(v, abs(ctrl.v)), sat + out.saturated
        plant.step(out.current_cmd, cfg.dt)
    return v, sat / (cfg.n_steps + 1)


def test_the_super_twisting_integral_does_not_wind_up_behind_a_drag_the_drive_cannot_overcome():
    # drag 1.1 N m (26.7 A at rest, plus the breakaway: more than the 30 A limit) keeps the current
    # saturated; integrating -k2 sgn(s) through that took v to 841 m/s^2. Held while saturated, it
    # stays within what it reaches on `paper` unsaturated.
    normal, sat_normal = super_twisting_integral({})
    stuck, sat_stuck = super_twisting_integral({"disturbances": {"actuator_torque": 1.1}})
    assert sat_normal < 0.01 and sat_stuck > 0.9
    assert stuck < 1.5 * normal < 20.0


def test_case6_gains_follow_levants_rule_for_the_perturbation_rate_measured_on_paper():
    # s' = u + phi, u = -k1 |s|^(1/2) sgn(s) + v - k_x s (the super-twisting terms), phi what the DOB
    # leaves; Levant's k1 = 1.5 sqrt(L), k2 = 1.1 L need |phi'| <= L. Measured here on `paper` with
    # exact sensors (the encoder's quantisation is noise, not perturbation), phi' filtered at 10 Hz:
    # L must bound 95 % of the travel and arrival, and not be a bound so loose it means nothing.
    from controller.trajectory import Trajectory
    cfg = load_config()
    st, g = cfg.controller.sta, cfg.controller.smc
    assert st.k1 == pytest.approx(1.5 * math.sqrt(st.perturbation_rate)) and st.k2 == pytest.approx(1.1 * st.perturbation_rate)
    plant, ctrl = CranePlant(cfg.rig, cfg.disturbances), make_controller(6, cfg.controller)
    traj = Trajectory(cfg.trajectory, cfg.controller.nominal)
    s, u = [], []
    for k in range(cfg.n_steps + 1):
        v = ctrl.v                                             # the v this period's law uses
        out = ctrl.step(Measurement(plant.state.q, plant.state.theta), traj.sample(k * cfg.dt), cfg.dt)
        s.append(out.sliding)
        u.append(-st.k1 * math.sqrt(abs(out.sliding)) * math.copysign(1.0, out.sliding) + v - g.k_x * out.sliding)
        plant.step(out.current_cmd, cfg.dt)
    phi = np.gradient(np.array(s), cfg.dt) - np.array(u)
    a = 1.0 - math.exp(-2.0 * math.pi * 10.0 * cfg.dt)
    filt, y = np.empty_like(phi), phi[0]
    for i, p in enumerate(phi):
        y += a * (p - y)
        filt[i] = y
    rate = np.abs(np.gradient(filt, cfg.dt))[int(cfg.trajectory.t0 / cfg.dt):]
    p95 = float(np.percentile(rate, 95))
    assert p95 <= st.perturbation_rate <= 4 * p95


def adaptive_run(overrides: dict, seconds: float) -> tuple[np.ndarray, np.ndarray]:
    """Case 7 on a rig: (its M^ per cycle, the rig's true crank-axis inertia per cycle, both in the
    nominal model's units: J_m N^2 + (m_x + m) J(q)^2 scaled by G_r K_t~ / (N K_t))."""
    from controller.trajectory import Trajectory
    cfg = load_config(None, overrides)
    plant, ctrl = CranePlant(cfg.rig, cfg.disturbances), make_controller(7, cfg.controller)
    traj = Trajectory(cfg.trajectory, cfg.controller.nominal)
    r, scale = cfg.rig, cfg.controller.nominal.torque_per_amp / (cfg.rig.gear_ratio * cfg.rig.torque_constant)
    m_hat, m_true = [], []
    for k in range(int(seconds / DT)):
        out = ctrl.step(Measurement(plant.state.q, plant.state.theta), traj.sample(k * DT), DT)
        plant.step(out.current_cmd, DT)
        jac = plant.linkage.jacobian(plant.state.q)
        m_hat.append(ctrl.inertia)
        m_true.append((r.motor_inertia * r.gear_ratio ** 2 + (r.trolley_mass + r.load_mass) * jac ** 2) * scale)
    return np.array(m_hat), np.array(m_true)


def test_the_adaptive_dob_converges_to_a_known_inertia_off_its_bound():
    # a rig whose inertia the linkage hardly changes (the motor's J_m N^2 = 8 kg m^2 against a 0.02 kg
    # trolley and load): 0.80 in the nominal model's units, 1.6x the nominal M~ = 0.5. One 15 s move.
    known = {"trolley_mass": 0.01, "load_mass": 0.01, "motor_inertia": 3.2e-3, "coulomb_friction": 0.0,
             "trolley_damping": 0.0, "motor_damping": 0.0}
    m_hat, m_true = adaptive_run({"scenario": "nominal", "rig": known}, 15.0)
    assert np.ptp(m_true) < 0.01 * m_true.mean()                            # a known, constant inertia
    a = ControllerConfig().adob
    assert m_hat[6000:] == pytest.approx(m_true[6000:], rel=0.1)              # within 10 % once the move is done
    assert m_hat.max() < 0.95 * a.max_ratio * ControllerConfig().nominal.inertia   # never at its bound
    # the old regressor (theta_ref'', not filtered as the DOB filters) went the wrong way here: 0.24
    assert abs(m_hat[-1] - m_true[-1]) < abs(0.5 - m_true[-1])                  # closer than where it started


def test_on_paper_the_adaptive_dob_ends_at_the_rigs_inertia_where_the_trolley_stops():
    # paper's inertia varies 0.25-0.77 along the travel (J(q)); after the move M^ sits at the rig's
    # inertia where the trolley rests, although the drag that starts with the move drives it to its
    # bound for a while (docs/controllers.md)
    m_hat, m_true = adaptive_run({}, 15.0)
    assert m_hat[-1] == pytest.approx(m_true[-1], rel=0.1)
    assert np.ptp(m_true) > 0.4


def adapted_inertia(rig_overrides: dict) -> float:
    """Case 7 through the LSPB move on the nominal rig with other true parameters: its M^ after 6 s."""
    return float(adaptive_run({"scenario": "nominal", "rig": rig_overrides}, 6.0)[0][-1])


def test_the_adaptive_dob_learns_the_inertia_in_the_direction_the_rig_differs():
    # On the nominal rig (no drag or breakaway starting with the move, which the law would also
    # attribute to inertia: docs/controllers.md): a weaker motor (K_t -30 %) needs more current per
    # acceleration, the same as a larger inertia in the nominal model's units; a stronger one less.
    m0 = ControllerConfig().nominal.inertia
    weak, same, strong = (adapted_inertia({"torque_constant": 0.0412 * f}) for f in (0.7, 1.0, 1.3))
    assert weak > same > strong
    assert weak / strong > 1.2          # part of the way to the motors' 1.86 in one 6 s move (measured 1.54)
    assert 0.4 * m0 < strong and weak < 2.5 * m0                   # learnt, not held at its projection


def test_the_adaptive_dob_keeps_case_5s_continuous_current():
    cfg = load_config()
    runs = {c: run_offline(cfg, c) for c in (4, 7)}
    assert runs[7].metrics.current_total_variation < 0.05 * runs[4].metrics.current_total_variation
