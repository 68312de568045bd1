"""`hil bench`'s summary and progress plan (the bench itself runs minutes: docs/performance.md)."""
import json
from pathlib import Path

import pytest

from hil.offline.bench import compare, stages, summary_table
from runtime.row import PHASES

ROOT = Path(__file__).resolve().parents[3]


def test_summary_table_gives_the_ratios_per_rate_from_a_recorded_bench():
    res = json.loads((ROOT / "docs" / "bench-results.json").read_text())
    text = summary_table(res)
    for rate, e in res["jitter"].items():
        line = next(s for s in text.splitlines() if s.strip().startswith(f"{rate}Hz"))
        assert str(e["p99_ratio_vs_stdlib_loop"]) in line and e["controller"]["result"] in line
    assert f"{res['lockstep']['x_real_time_median']}x real time" in text
    assert len(text.splitlines()) < 15                          # compact: the JSON has the rest


def test_summary_table_gives_each_phase_of_the_cycle_where_the_bench_measured_them():
    res = json.loads((ROOT / "docs" / "bench-results.json").read_text())
    res["jitter"]["1000"]["controller"]["phases_us"] = {
        p: {"median": m, "p99": 3 * m} for p, m in zip(PHASES, (21.0, 14.0, 38.0, 9.0, 6.0))}
    line = next(s for s in summary_table(res).splitlines() if "cycle phases" in s)
    assert line.strip().startswith("1000Hz")
    assert "poll 21.0 / 63.0" in line and "controller 38.0 / 114.0" in line and "observe 6.0 / 18.0" in line


def test_the_progress_plan_covers_every_stage_with_its_expected_length():
    plan = stages(60.0, [1000.0, 2000.0])
    assert len(plan) == 3 + 4 * 2
    assert sum(s for _, s in plan) == 5 + 30 + 5 + 2 * (60 * 2 + 68 * 2)


def test_compare_flags_what_got_worse_past_the_threshold_and_nothing_else():
    old = json.loads((ROOT / "docs" / "bench-results.json").read_text())
    new = json.loads(json.dumps(old))
    new["jitter"]["1000"]["controller"]["compute_us"]["median"] *= 2.0          # a slower cycle
    new["lockstep"]["x_real_time_median"] /= 1.6                                  # lockstep slower
    new["jitter"]["1000"]["p99_ratio_vs_stdlib_loop"] /= 3                        # better: fine
    new["jitter"]["1000"]["controller"]["overruns_per_1000"] = 2.2                # 1.73 -> 2.2: within 1.5x
    del new["jitter"]["2000"]["p99_ratio_vs_cyclictest"]                          # not measured now
    rows = {r.figure: r for r in compare(old, new, 1.5)}
    bad = {k for k, r in rows.items() if r.regressed}
    assert bad == {"jitter.1000.controller.compute_us.median", "lockstep.x_real_time_median",
                   "jitter.2000.p99_ratio_vs_cyclictest"}
    assert rows["lockstep.x_real_time_median"].worse == pytest.approx(1.6)
    assert rows["jitter.1000.p99_ratio_vs_stdlib_loop"].worse == pytest.approx(1 / 3, rel=0.01)


def test_overruns_from_none_are_compared_over_a_floor_not_as_infinitely_worse():
    base = {"jitter": {"1000": {"controller": {"overruns_per_1000": 0.0}}}}
    assert not compare(base, {"jitter": {"1000": {"controller": {"overruns_per_1000": 0.4}}}}, 1.5)[0].regressed
    assert compare(base, {"jitter": {"1000": {"controller": {"overruns_per_1000": 3.0}}}}, 1.5)[0].regressed


def test_a_deliberately_slowed_controller_is_caught_as_a_regression(monkeypatch, tmp_path):
    # the controller phase slowed by a 200 us sleep per step, as a test build would: step_cost measures
    # it, and `hil bench --compare --from` exits 4 naming every case
    import time

    import hil.offline.bench as bench
    from hil.cli import main
    from hil.config import load_config
    exp = load_config(None, {"trajectory": {"duration": 5.4}})
    fast = {"step_cost_us": bench.step_cost(exp)}
    real = bench.make_controller

    def slow_controller(case, cfg):
        ctrl = real(case, cfg)
        step = ctrl.step

        def slow_step(m, ref, dt):
            t_end = time.perf_counter() + 200e-6
            while time.perf_counter() < t_end:
                pass
            return step(m, ref, dt)
        ctrl.step = slow_step
        return ctrl
    monkeypatch.setattr(bench, "make_controller", slow_controller)
    slow = {"step_cost_us": bench.step_cost(exp)}
    (tmp_path / "old.json").write_text(json.dumps(fast))
    (tmp_path / "new.json").write_text(json.dumps(slow))
    assert all(r.regressed for r in compare(fast, slow, 1.5))
    assert main(["bench", "--compare", str(tmp_path / "old.json"), "--from", str(tmp_path / "new.json")]) == 4
    assert main(["bench", "--compare", str(tmp_path / "old.json"), "--from", str(tmp_path / "old.json")]) == 0
    assert main(["bench", "--compare", str(tmp_path / "old.json"), "--threshold", "0.5",
                 "--from", str(tmp_path / "new.json")]) == 2
