"""`hil sweep`: scenarios drawn reproducibly, the batch's figures are each scenario's own offline run,
and the worst scenarios replay from their TOML."""
import csv
from dataclasses import replace

import pytest

from controller.errors import ConfigError
from hil.config import load_config
from hil.offline.simulate import run_offline
from hil.offline.findings import PERTURBED, perturbations
from hil.offline.metrics import Metrics
from hil.offline.sweep import COUNTERFACTUALS, failed_of, run_sweep, scenario, write_outputs


def short(n=6, batch=4):
    exp = load_config(None, {"trajectory": {"duration": 8.0}})
    # with the loop effects on: stale samples and late cycles replay too
    return replace(exp, sweep=replace(exp.sweep, n=n, batch=batch, seed=3, stale_max=0.05, late_max=0.02))


def test_scenario_i_is_the_same_whatever_n_and_stays_in_its_ranges():
    exp = short()
    a, pa = scenario(exp, 4)
    b, pb = scenario(replace(exp, sweep=replace(exp.sweep, n=1000)), 4)
    assert replace(a, sweep=b.sweep) == b and pa == pb        # only the sweep settings themselves differ
    sw, rig = exp.sweep, exp.rig
    for i in range(50):
        _, p = scenario(exp, i)
        assert abs(p["trolley_mass"] / rig.trolley_mass - 1) <= sw.trolley_mass_rel
        assert abs(p["drag_torque"] / exp.disturbances.actuator_torque - 1) <= sw.drag_torque_rel
        assert 0 <= p["psd_latency_s"] <= sw.psd_latency_max_s + 5e-4 and p["encoder_counts"] in (4096, 8192, 16384)
    draws = [scenario(exp, i) for i in range(60)]
    assert {p["encoder_counts"] for _, p in draws} == {4096, 8192, 16384}      # the configured top one too
    for c, p in draws:                                     # the friction scale moves breakaway and kinetic together
        assert c.rig.static_friction == pytest.approx(rig.static_friction * p["friction_scale"])
        assert c.rig.coulomb_friction == pytest.approx(rig.coulomb_friction * p["friction_scale"])


def test_a_run_fails_outside_any_pass_limit_whatever_the_sign():
    sw = short().sweep
    ok = Metrics(-0.01, 0.001, 0.1, 100.0, 0.1, 9.0, 0.0)
    bad = [replace(ok, max_overshoot=-0.06), replace(ok, max_overshoot=0.06), replace(ok, steady_state_error=-0.006),
           replace(ok, steady_state_error=0.006), replace(ok, sway_peak_to_peak=0.25),
           replace(ok, steady_state_error=float("nan"))]
    assert list(failed_of([ok] + bad, sw)) == [False] + [True] * len(bad)


def test_the_robustness_grid_moves_each_parameter_down_and_up_once():
    cfg = load_config()
    pts = perturbations(cfg)
    base = {k: getattr(getattr(cfg, k[0]), k[1]) for k in PERTURBED}
    for j, k in enumerate(PERTURBED):
        down, up = pts[2 * j], pts[2 * j + 1]
        assert down[k] == pytest.approx(0.8 * base[k]) and up[k] == pytest.approx(1.2 * base[k])
        assert all(down[o] == base[o] == up[o] for o in PERTURBED if o != k)
    assert len(pts) == 2 * len(PERTURBED) + 12


def test_a_counterfactual_reruns_the_same_draws_with_only_its_factor_removed():
    exp = replace(short(n=3), sweep=replace(short(n=3).sweep, stale_max=0.0, late_max=0.0, gust_max=2.0))
    no_gust = run_sweep(exp, 5, remove="no gust")
    # the same draws with gusts of 0 N (gust_max = 0 still draws them, so the other draws stay)
    calm = run_sweep(replace(exp, sweep=replace(exp.sweep, gust_max=0.0)), 5)
    assert [m.sway_peak_to_peak for m in no_gust.metrics] == pytest.approx([m.sway_peak_to_peak for m in calm.metrics],
                                                                           rel=1e-12)
    gusty = run_sweep(exp, 5)
    assert max(abs(a.sway_peak_to_peak - b.sway_peak_to_peak) for a, b in zip(gusty.metrics, calm.metrics)) > 1e-3
    assert set(COUNTERFACTUALS) >= {"no gust", "no drag torque", "no rail friction"}


def test_every_scenarios_figures_are_its_own_offline_run_and_the_worst_replay_from_their_toml(tmp_path):
    exp = short()
    r = run_sweep(exp, 5)                                  # two batches (4 + 2)
    assert len(r.metrics) == 6
    for p, m in zip(r.params, r.metrics):
        off = run_offline(scenario(exp, p["scenario"])[0], 5).metrics
        for k in ("max_overshoot", "steady_state_error", "sway_peak_to_peak", "current_total_variation"):
            assert getattr(m, k) == pytest.approx(getattr(off, k), rel=1e-9, abs=1e-12), (p["scenario"], k)
    paths = write_outputs(tmp_path, r, exp, worst=2)
    rows = list(csv.DictReader(open(paths[0])))
    assert [int(x["scenario"]) for x in rows] == list(range(6))
    worst = [p for p in paths if p.name.startswith("worst_")]
    j = int(worst[0].stem.split("scenario")[1])
    replay = run_offline(load_config(worst[0]), 5).metrics
    assert replay.sway_peak_to_peak == pytest.approx(r.metrics[j].sway_peak_to_peak, rel=1e-9)
    assert replay.sway_peak_to_peak == max(m.sway_peak_to_peak for m in r.metrics)


def test_sweep_settings_are_validated_naming_the_field(tmp_path):
    p = tmp_path / "s.toml"
    p.write_text("[sweep]\nload_mass_rel = 1.5\n")
    with pytest.raises(ConfigError, match="sweep.load_mass_rel"):
        load_config(p)
