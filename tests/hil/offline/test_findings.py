"""The findings checker on figures whose answers are known: the paper's own Table II, then for every
claim a synthetic change of one figure on which that claim fails."""
import math
from dataclasses import replace

import pytest

from hil.offline.findings import NO_INTEGRAL, CaseFigures, evaluate
from hil.offline.metrics import PAPER_TABLE_II, Metrics

# what the paper describes qualitatively: chattering (Fig. 16: case 2 most, case 4 less, case 5 none)
# as total variation [A/s] and as current RMS above CHATTER_HZ while travelling [A]; sway settling (Fig. 15)
TV = {1: 50.0, 2: 13000.0, 3: 400.0, 4: 11000.0, 5: 120.0}
HF = {1: 0.1, 2: 8.0, 3: 0.5, 4: 6.0, 5: 0.2}
SETTLE = {1: 14.0, 2: 11.5, 3: 14.7, 4: 9.5, 5: 8.5}
DEV = {1: 3.0, 2: 2.9, 3: 0.4, 4: 0.6, 5: 0.65}      # max |sway - reference| while travelling [deg]


def paper_figures() -> dict:
    out = {}
    for c, (ov, sse, pp) in PAPER_TABLE_II.items():
        ov = -abs(ov)                    # case 1's row is read as a magnitude (findings.py docstring)
        out[c] = CaseFigures(Metrics(ov, sse, pp, TV[c], math.nan, SETTLE[c], 0.0), travel_sway_dev=DEV[c],
                             final_sway_pp=0.05, reached_target=c != 1, travel_chatter=HF[c])
    no_i = out[5].metrics
    out[NO_INTEGRAL] = replace(out[5], metrics=replace(no_i, steady_state_error=-0.01))
    return out


def changed(figs: dict, case, **fields) -> dict:
    """figs with one case's figures changed (Metrics fields or CaseFigures fields by name)."""
    f = figs[case]
    mf = {k: v for k, v in fields.items() if k in Metrics.__dataclass_fields__}
    cf = {k: v for k, v in fields.items() if k not in mf}
    return {**figs, case: replace(f, metrics=replace(f.metrics, **mf), **cf)}


def by_key(figs) -> dict:
    return {f.key: f.holds for f in evaluate(figs)}


def test_the_papers_own_table_satisfies_its_text_except_where_the_paper_contradicts_itself():
    held = by_key(paper_figures())
    # Table II's arrival sway has case 2 (0.65) above case 3 (0.5) while the text says case 3 is highest
    assert held.pop("arrival_sway_most_3") is False
    # the conclusion calls case 5 best in position error and sway; Table II has case 4 at 0.019 m vs
    # 0.020 m overshoot and 0.001 vs 0.002 deg
    assert held.pop("case5_best") is False
    assert all(held.values()), [k for k, v in held.items() if not v]


# for each claim: a change of the paper's figures that a correct checker must call "does not hold"
FAILS_ON = {
    "case1_fails": lambda f: changed(f, 1, reached_target=True),
    "case1_swings": lambda f: changed(f, 3, sway_peak_to_peak=1.8),
    "cases2to5_track": lambda f: changed(f, 3, sway_peak_to_peak=0.9),           # more than half of case 1's
    "travel_sway_least_3": lambda f: changed(f, 3, travel_sway_dev=0.7),
    "travel_sway_most_2": lambda f: changed(f, 4, travel_sway_dev=3.0),
    "travel_sway_4_eq_5": lambda f: changed(f, 5, travel_sway_dev=0.83),          # 0.6 vs 0.83: 28 % apart
    "arrival_sway_most_3": lambda f: f,                                          # the paper's own table
    "case2_sway_dies_out": lambda f: changed(f, 2, final_sway_pp=0.2),
    "arrival_sway_4_eq_5": lambda f: changed(f, 5, sway_peak_to_peak=0.0021),     # 2.1x case 4's
    "fastest_convergence_4_5": lambda f: changed(f, 4, sway_settling_time=12.0),
    "overshoot_most_2": lambda f: changed(f, 3, max_overshoot=-0.4),
    "overshoot_3_4_5_same": lambda f: changed(f, 3, max_overshoot=-0.03),          # 1.58x case 4's
    "sse_most_3": lambda f: changed(f, 2, steady_state_error=-0.02),
    "sse_3_about_2x_2": lambda f: changed(f, 3, steady_state_error=-0.021),        # 4.2x case 2's
    "sse_2_about_5x_4_5": lambda f: changed(f, 4, steady_state_error=-0.0025),     # case 2 only 2x case 4's
    "integral_reduces_sse": lambda f: changed(f, NO_INTEGRAL, steady_state_error=0.0015),
    "chatter_most_2": lambda f: changed(f, 4, travel_chatter=9.0),
    "chatter_4_less_but_present": lambda f: changed(f, 4, travel_chatter=1.5),     # under 10x case 5's
    "case5_chattering_free": lambda f: changed(f, 5, travel_chatter=2.5),          # a ripple with TV still low
    "filter_preserves_robustness": lambda f: changed(f, 5, max_overshoot=-0.03),
    "table2_sse_order": lambda f: changed(f, 5, steady_state_error=0.006),
    "table2_sway_order": lambda f: changed(f, 4, sway_peak_to_peak=0.3),
    "table2_case1_worst": lambda f: changed(f, 2, max_overshoot=-0.8),
    "case5_best": lambda f: f,                                                   # the paper's own table
}


def test_every_claim_has_a_failing_input():
    assert set(FAILS_ON) == set(by_key(paper_figures()))


@pytest.mark.parametrize("key", sorted(FAILS_ON))
def test_each_claim_fails_when_its_figure_moves(key):
    assert by_key(FAILS_ON[key](paper_figures()))[key] is False


@pytest.mark.parametrize("key,fix", [
    ("arrival_sway_most_3", lambda f: changed(f, 3, sway_peak_to_peak=0.7)),
    ("case5_best", lambda f: changed(changed(f, 5, max_overshoot=-0.018, sway_peak_to_peak=0.0009),
                                     5, steady_state_error=0.0005)),
])
def test_the_two_claims_the_paper_breaks_hold_once_its_figures_agree(key, fix):
    assert by_key(fix(paper_figures()))[key] is True


def test_sub_threshold_changes_keep_each_claim():
    # the other side of each threshold: the same claims hold a little inside it
    f = paper_figures()
    assert by_key(changed(f, 5, travel_sway_dev=0.74))["travel_sway_4_eq_5"]      # 19 % apart
    assert by_key(changed(f, 3, max_overshoot=-0.028))["overshoot_3_4_5_same"]    # 1.47x
    assert by_key(changed(f, 5, travel_chatter=0.59))["case5_chattering_free"]    # 9.8 % of case 4's
    assert by_key(changed(f, NO_INTEGRAL, steady_state_error=0.0021))["integral_reduces_sse"]
    # a sway that never left the settling band after the travel has settled at once, not never
    assert by_key(changed(f, 4, sway_settling_time=math.nan))["fastest_convergence_4_5"]
    assert not by_key(changed(f, 2, sway_settling_time=math.nan))["fastest_convergence_4_5"]
