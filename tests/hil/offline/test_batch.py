"""The batch simulator (numpy across scenarios) against the scalar offline simulator: to 1e-9, every case."""
from dataclasses import replace

import numpy as np
import pytest

from controller.cases import CASES
from controller.errors import ConfigError
from hil.config import load_config
from hil.offline.batch import run_batch
from hil.offline.simulate import run_offline

SMOOTH = {"friction_model": "smooth", "friction_velocity": 0.002}     # the smooth rail (paper's is stick-slip)
SCENARIOS = [
    {"rig": SMOOTH},
    {"rig": {**SMOOTH, "trolley_mass": 3.9, "load_mass": 1.3, "rope_length": 0.6, "torque_constant": 0.038},
     "psd": {"latency_s": 0.004, "noise_std": 2e-4, "seed": 7}},
    {"rig": {**SMOOTH, "coulomb_friction": 7.5, "static_friction": 12.0, "stribeck_velocity": 0.02},
     "disturbances": {"actuator_torque": 0.7, "wind": "gust", "wind_force": 1.5, "wind_start": 2.0, "wind_duration": 0.8},
     "encoder": {"counts_per_rev": 4096}},
    {"scenario": "nominal", "disturbances": {"wind": "step", "wind_force": 0.5, "wind_start": 4.0}},
]
# the stick-slip rail: stops and breakaways inside sub-steps, a gust against a stuck trolley, an end stop
STICK_SLIP = [
    {"rig": {"friction_model": "stick_slip"}},
    {"rig": {"friction_model": "stick_slip", "coulomb_friction": 4.0, "static_friction": 7.0, "load_mass": 1.4},
     "disturbances": {"wind": "gust", "wind_force": 2.0, "wind_start": 5.0, "wind_duration": 0.7}},
    {"rig": {"friction_model": "stick_slip", "static_friction": 8.0},
     "disturbances": {"actuator_torque": 1.2, "actuator_torque_start": 0.0}},
    {"disturbances": {"actuator_torque": 1.1}},              # the current saturated: case 6's anti-windup
]


def assert_each_scenario_is_its_scalar_run(scenarios: list[dict], case: int) -> None:
    cfgs = [load_config(None, {**s, "trajectory": {"duration": 8.0}}) for s in scenarios]
    b = run_batch(cfgs, case)
    for i, cfg in enumerate(cfgs):
        d = run_offline(cfg, case).data
        for col, got in (("position_error", b.position_error), ("sway_angle", b.sway_angle),
                         ("current_cmd", b.current_cmd)):
            assert np.max(np.abs(got[:, i] - d[col])) < 1e-9, (case, i, col, np.max(np.abs(got[:, i] - d[col])))


@pytest.mark.parametrize("case", sorted(CASES))
def test_each_scenario_of_a_batch_is_its_scalar_offline_run(case):
    assert_each_scenario_is_its_scalar_run(SCENARIOS, case)


@pytest.mark.parametrize("case", [1, 2, 5, 6, 7])
def test_a_stick_slip_batch_locates_each_scenarios_events_as_its_scalar_run_does(case):
    assert_each_scenario_is_its_scalar_run(STICK_SLIP, case)


def test_a_batch_mixing_friction_models_is_refused():
    with pytest.raises(ConfigError, match="friction model"):
        run_batch([load_config(None, SCENARIOS[0]), load_config(None, STICK_SLIP[0])], 5)


@pytest.mark.parametrize("case", [2, 5, 7])
def test_stale_samples_and_late_cycles_are_simulated_alike_in_both(case):
    eff = {"loop_effects": {"stale_probability": 0.05, "late_probability": 0.03, "late_fraction": 0.6}}
    cfgs = [load_config(None, {**s, **eff, "trajectory": {"duration": 6.0}}) for s in SCENARIOS[:3]]
    cfgs = [replace(c, loop_effects=replace(c.loop_effects, seed=10 + i)) for i, c in enumerate(cfgs)]
    b = run_batch(cfgs, case)
    clean = run_offline(load_config(None, {**SCENARIOS[0], "trajectory": {"duration": 6.0}}), case).data
    assert np.max(np.abs(b.current_cmd[:, 0] - clean["current_cmd"])) > 1e-3      # the effects change the run
    for i, cfg in enumerate(cfgs):
        d = run_offline(cfg, case).data
        assert np.max(np.abs(b.current_cmd[:, i] - d["current_cmd"])) < 1e-9, (case, i)
        assert np.max(np.abs(b.position_error[:, i] - d["position_error"])) < 1e-9, (case, i)
