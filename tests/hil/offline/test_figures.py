"""The paper's figures: what each panel shows, read back from the matplotlib Figures."""
import numpy as np
import pytest

from hil.config import load_config
from hil.offline.figures import figure_case, figure_compare, figure_overlay, write_case_figures
from hil.offline.simulate import run_offline

pytest.importorskip("matplotlib")


@pytest.fixture(scope="module")
def runs():
    cfg = load_config()
    return cfg, {c: run_offline(cfg, c).data for c in (1, 4, 5)}


def spans(ax):
    return [p for p in ax.patches if p.get_label() == "arrival window"]


def test_per_case_figure_has_the_papers_five_panels_with_limits_window_and_dob(runs):
    cfg, d = runs
    fig = figure_case(5, d[5], cfg, (10.0, 15.0))
    labels = [a.get_ylabel() for a in fig.axes]
    assert [lab.split()[0] for lab in labels] == ["position", "position", "sway", "sliding", "motor"]
    cur = fig.axes[4]
    lim = cfg.controller.current_limit
    assert sorted(line.get_ydata()[0] for line in cur.lines if line.get_linestyle() == ":") == [-lim, lim]
    assert any("DOB" in line.get_label() for line in cur.lines)      # case 5 has a DOB: its estimate is drawn
    assert all(len(spans(a)) == 1 for a in fig.axes)
    box = spans(fig.axes[0])[0].get_window_extent().transformed(fig.axes[0].transData.inverted())
    assert (box.x0, box.x1) == pytest.approx((10.0, 15.0))


def test_a_safety_stop_is_marked_where_it_happened(runs):
    cfg, d = runs
    cut = {k: v[:3001] for k, v in d[5].items()}
    fig = figure_case(5, cut, cfg, (10.0, 15.0), stop=3.0)
    assert all(any(line.get_label().startswith("safety stop 3.00") for line in a.lines) for a in fig.axes)


def test_the_comparison_keeps_cases_4_and_5_readable_beside_a_failing_case_1(runs):
    cfg, d = runs
    fig = figure_compare(d, cfg, (10.0, 15.0))
    err, sway = fig.axes[2], fig.axes[3]
    assert err.get_yscale() == "symlog" and sway.get_yscale() == "symlog"
    # case 1's error is hundreds of mm, case 5's below one: on a symlog axis both span visible height
    lo, hi = err.get_ylim()
    e1 = np.abs(d[1]["position_error"]).max() * 1e3
    e5 = np.abs(d[5]["position_error"][d[5]["time"] > 10]).max() * 1e3
    assert e1 > 100 and e5 < 1 and max(-lo, hi) >= e1
    assert len(fig.axes) == 4 + 3                                      # trajectory, sway ref, error, sway, currents


def test_the_comparison_draws_the_trajectory_of_figs_4_to_7(runs):
    cfg, d = runs
    fig = figure_compare(d, cfg, (10.0, 15.0))
    tr = cfg.trajectory
    pos, vel, acc = (line.get_ydata() for line in fig.axes[0].lines[:3])
    assert pos[0] == pytest.approx(tr.start_position) and pos[-1] == pytest.approx(tr.end_position)
    assert max(vel) == pytest.approx(tr.v_max, rel=1e-3)
    assert max(acc) == pytest.approx(tr.v_max / tr.t_ramp_up, rel=1e-3)    # the LSPB's ramp
    ref = fig.axes[1].lines[0].get_ydata()
    assert 1.0 < max(np.abs(ref)) < 5.0                                # eq. (2)'s sway reference, degrees


def test_the_comparison_has_no_overlapping_tick_labels_and_a_legible_legend(runs):
    cfg, d = runs
    fig = figure_compare(d, cfg, (10.0, 15.0))
    fig.canvas.draw()
    r = fig.canvas.get_renderer()
    for a in fig.axes:
        boxes = sorted((lab.get_window_extent(r) for lab in a.get_yticklabels() if lab.get_text()), key=lambda b: b.y0)
        for lower, upper in zip(boxes, boxes[1:]):
            assert lower.y1 <= upper.y0 + 0.5, (a.get_ylabel(), [lab.get_text() for lab in a.get_yticklabels()])
    legend = fig.legends[0]
    assert {t.get_text() for t in legend.get_texts()} == {"case 1", "case 4", "case 5"}
    assert min(t.get_fontsize() for t in legend.get_texts()) >= 9


def test_overlay_and_files(runs, tmp_path):
    cfg, d = runs
    fig = figure_overlay(5, d[5], d[4], ("real time", "offline"), (10.0, 15.0))
    assert {line.get_label() for line in fig.axes[0].lines} >= {"real time", "offline"}
    paths = write_case_figures(tmp_path, d, cfg, (10.0, 15.0))
    assert sorted(p.name for p in paths) == ["fig_case1.png", "fig_case4.png", "fig_case5.png", "fig_compare.png"]
    assert all(p.stat().st_size > 10_000 for p in paths)


def test_the_timing_figure_shows_the_stall_under_a_current_spike(runs):
    """A host stall at 5.0 s (the loop woke 30 ms late) and the current spike that followed it: the
    timing figure marks the stall on the current panel at the spike's time, and not elsewhere."""
    from hil.offline.figures import figure_timing
    cfg, d = runs
    d5 = {k: v.copy() for k, v in d[5].items()}
    n = len(d5["time"])
    k = int(round(5.0 * cfg.control_rate_hz))
    d5["current_cmd"][k:k + 3] = 25.0
    timing = {"cycle": np.arange(n), "wake_jitter_us": np.full(n, 40.0), "compute_us": np.full(n, 150.0),
              "latency_us": np.full(n, 300.0)}
    timing["wake_jitter_us"][k] = 30_000.0
    fig = figure_timing(5, d5, timing, cfg, (10.0, 15.0), "case 5, scenario paper, real time 1000 Hz: completed")
    cur = fig.axes[0]
    marks = [c for c in cur.collections if c.get_label().startswith("host held the loop up (1 cycles)")]
    assert len(marks) == 1
    (seg,) = marks[0].get_segments()
    assert seg[0][0] == pytest.approx(d5["time"][k])
    assert "scenario paper" in fig._suptitle.get_text() and "completed" in fig._suptitle.get_text()
    assert [a.get_ylabel() for a in fig.axes] == ["motor current [A]", "wake-up lateness [us]", "time [us]"]
