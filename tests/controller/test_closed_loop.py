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
    m4, m5, m6 = (run_offline(cfg, c).metrics for c in (4, 5, 6))
    assert abs(m6.steady_state_error) < 0.001 and abs(m6.max_overshoot) < 2 * abs(m5.max_overshoot)
    assert m6.current_total_variation < 0.2 * m4.current_total_variation
    assert m6.saturation_share < 0.01 < m4.saturation_share


def adapted_inertia(rig_overrides: dict) -> float:
    """Case 7 through the LSPB move on a rig with other true parameters: its M^ after the move."""
    from controller.trajectory import Trajectory
    cfg = load_config(None, {"scenario": "nominal", "rig": rig_overrides})
    plant, ctrl = CranePlant(cfg.rig, cfg.disturbances), make_controller(7, cfg.controller)
    traj = Trajectory(cfg.trajectory, cfg.controller.nominal)
    for k in range(int(6.0 / DT)):
        out = ctrl.step(Measurement(plant.state.q, plant.state.theta), traj.sample(k * DT), DT)
        plant.step(out.current_cmd, DT)
    return ctrl.inertia


def test_the_adaptive_dob_learns_the_inertia_in_the_direction_the_rig_differs():
    # On the nominal rig (no drag or breakaway starting with the move, which the law would also
    # attribute to inertia: docs/controllers.md): a weaker motor (K_t -30 %) needs more current per
    # acceleration, the same as a larger inertia in the nominal model's units; a stronger one less.
    m0 = ControllerConfig().nominal.inertia
    weak, same, strong = (adapted_inertia({"torque_constant": 0.0412 * f}) for f in (0.7, 1.0, 1.3))
    assert weak > same > strong
    assert weak / strong > 1.2          # part of the way to the motors' 1.86 in one 6 s move (measured 1.37)
    assert 0.4 * m0 < strong and weak < 2.5 * m0                   # learnt, not held at its projection


def test_the_adaptive_dob_tracks_the_move_better_than_case_5_without_chattering():
    cfg = load_config()
    runs = {c: run_offline(cfg, c) for c in (4, 5, 7)}
    t = runs[5].data["time"]
    travel = (t >= 1.0) & (t <= 5.4)
    rms = {c: float(np.sqrt(np.mean(r.data["position_error"][travel] ** 2))) for c, r in runs.items()}
    assert rms[7] < 0.5 * rms[5]                                     # measured 0.8 vs 4.2 mm
    assert runs[7].metrics.current_total_variation < 0.05 * runs[4].metrics.current_total_variation
    assert abs(runs[7].metrics.steady_state_error) < 0.001
