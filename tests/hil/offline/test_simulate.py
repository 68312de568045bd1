"""The `paper` scenario must reproduce Section IV's qualitative findings (issue 2)."""
import numpy as np
import pytest

from hil.config import load_config
from hil.offline.simulate import run_offline


@pytest.fixture(scope="module")
def runs():
    cfg = load_config()
    return {c: run_offline(cfg, c) for c in range(1, 6)}


def test_case1_fails_with_a_large_steady_state_error(runs):
    m = {c: r.metrics for c, r in runs.items()}
    assert abs(m[1].steady_state_error) > 0.05
    assert abs(m[1].steady_state_error) > 20 * max(abs(m[c].steady_state_error) for c in (2, 4, 5))


def test_case2_cures_it_with_visible_chattering(runs):
    m2, m5 = runs[2].metrics, runs[5].metrics
    assert abs(m2.steady_state_error) < 0.005
    assert m2.current_total_variation > 20 * m5.current_total_variation
    assert m2.current_hf_rms > 1.0                     # amperes of high-frequency current


def test_case3_has_the_worst_arrival_sway_of_cases_2_to_5(runs):
    pp = {c: runs[c].metrics.sway_peak_to_peak for c in (2, 3, 4, 5)}
    assert max(pp, key=pp.get) == 3


def test_cases_4_and_5_have_smallest_error_and_fastest_sway_convergence(runs):
    m = {c: r.metrics for c, r in runs.items()}
    for best in (4, 5):
        for other in (2, 3):
            assert abs(m[best].steady_state_error) < abs(m[other].steady_state_error)
            assert m[best].sway_settling_time < m[other].sway_settling_time


def test_case5_has_no_chattering(runs):
    m = {c: r.metrics for c, r in runs.items()}
    assert m[5].current_total_variation < m[4].current_total_variation / 20
    assert m[5].current_hf_rms < 0.1 * m[4].current_hf_rms


def test_dob_estimates_the_injected_drag_torque(runs):
    # paper scenario: 0.85 N m on the motor shaft = 42.5 N m at the crank, i.e. 20.6 A of true torque;
    # in the nominal model's units (G_r K_t~ = 0.206 N m/A) that is about 4.25 N m.
    cfg = load_config()
    d = runs[4].data
    hold = d["time"] > 12
    true_amps = cfg.disturbances.actuator_torque / cfg.rig.torque_constant
    mean_current = d["current_cmd"][hold].mean()
    assert mean_current == pytest.approx(true_amps, rel=0.1)
    est = d["disturbance_estimate"][hold].mean()
    assert est == pytest.approx(true_amps * cfg.controller.nominal.torque_per_amp, rel=0.1)


def test_offline_run_is_deterministic(runs):
    again = run_offline(load_config(), 5)
    assert all(np.array_equal(again.data[k], runs[5].data[k]) for k in again.data)
