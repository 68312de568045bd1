"""The `paper` scenario must reproduce Section IV's qualitative findings (issue 2)."""
import numpy as np
import pytest

from controller.cases import PAPER_CASES
from hil.config import load_config
from hil.offline.findings import evaluate
from hil.offline.simulate import figures_of, run_offline


@pytest.fixture(scope="module")
def runs():
    cfg = load_config()
    return {c: run_offline(cfg, c) for c in PAPER_CASES}


def test_case1_fails_with_a_large_steady_state_error(runs):
    m = {c: r.metrics for c, r in runs.items()}
    assert abs(m[1].steady_state_error) > 0.05
    assert abs(m[1].steady_state_error) > 20 * max(abs(m[c].steady_state_error) for c in (2, 4, 5))


def test_case1_stalls_short_of_the_target_with_the_load_swinging_as_in_the_paper(runs):
    """Table II: case 1 ends 0.2 m off with 1.7 deg of arrival swing. On the sticking rail the trolley
    stalls: it stands still for seconds at a time while the load keeps swinging about it, and the
    load's pull breaks it away for a few millimetres now and then (stick-slip)."""
    d, m = runs[1].data, runs[1].metrics
    t, x = d["time"], d["trolley_position"]
    late = t >= 10.0
    assert abs(d["position_error"][-1]) > 0.1                                  # never reaches the target
    assert abs(x[late][-1] - x[late][0]) < 0.01                               # stalled: < 1 cm in 5 s
    still = np.flatnonzero(np.diff(x[late]) != 0.0)                           # the cycles where it moved
    gaps = np.diff(np.concatenate(([0], still, [late.sum() - 1]))) * 1e-3
    assert gaps.max() > 1.0                                                   # stuck for over a second
    assert m.sway_peak_to_peak > 1.0                                          # with the load swinging

# the Section IV findings the `paper` scenario reproduces (docs/scenarios.md lists all, and why the others do not)
HOLD_ON_PAPER = {"case1_fails", "case1_swings", "travel_sway_most_2", "arrival_sway_most_3", "case2_sway_dies_out",
                 "fastest_convergence_4_5", "overshoot_most_2", "sse_most_3", "chatter_most_2", "table2_sway_order",
                 "table2_case1_worst"}


def test_the_findings_docs_scenarios_claims_for_the_paper_scenario_hold(runs):
    held = {f.key for f in evaluate(figures_of(load_config(), {c: (r.data, r.metrics) for c, r in runs.items()}))
            if f.holds}
    assert held == HOLD_ON_PAPER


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
        assert abs(m[best].steady_state_error) < abs(m[3].steady_state_error) / 20     # the PD's drag offset
        for other in (2, 3):
            assert m[best].sway_settling_time < m[other].sway_settling_time
    # against case 2 both are within a fraction of a millimetre: where each sticks (the findings table)
    assert max(abs(m[k].steady_state_error) for k in (2, 4, 5)) < 5e-4


def test_case5s_current_does_not_switch(runs):
    # a twentieth of case 4's total variation: no switching (its 13 Hz ripple while travelling is
    # what makes `case5_chattering_free` fail in the findings table)
    m = {c: r.metrics for c, r in runs.items()}
    assert m[5].current_total_variation < m[4].current_total_variation / 20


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


@pytest.mark.parametrize("rail,case", [("stick_slip", 5), ("stick_slip", 4), ("smooth", 5)])
def test_table2_figures_do_not_depend_on_the_integrator_step(rail, case):
    # physics_dt 1 ms (the default) against 0.2 ms: the arrival sway within 10 %, the overshoot within
    # 0.2 mm. (The smooth rail's stiff band is not converged at 1 ms for the chattering case 4: 0.056
    # vs 0.073 deg at 50 us; docs/scenarios.md.)
    over = {"rig": {"friction_model": rail, "friction_velocity": 0.002}}
    m = {dt: run_offline(load_config(None, {"rig": {**over["rig"], "physics_dt": dt}}), case).metrics
         for dt in (1e-3, 2e-4)}
    assert m[1e-3].sway_peak_to_peak == pytest.approx(m[2e-4].sway_peak_to_peak, rel=0.1)
    assert m[1e-3].max_overshoot == pytest.approx(m[2e-4].max_overshoot, abs=2e-4)
