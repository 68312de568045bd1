"""The findings checker on figures whose answers are known: the paper's own Table II."""
import math

from hil.offline.findings import CaseFigures, evaluate
from hil.offline.metrics import PAPER_TABLE_II, Metrics

# chattering the paper describes qualitatively (Fig. 16): case 2 most, case 4 less, case 5 none
TV = {1: 50.0, 2: 13000.0, 3: 400.0, 4: 11000.0, 5: 120.0}
SETTLE = {1: 14.0, 2: 11.5, 3: 14.7, 4: 9.5, 5: 8.5}


def paper_figures(**change) -> dict:
    out = {}
    for c, (ov, sse, pp) in PAPER_TABLE_II.items():
        ov = -abs(ov)                    # case 1's row is read as a magnitude (findings.py docstring)
        m = Metrics(ov, sse, pp, TV[c], math.nan, SETTLE[c], 0.0)
        out[c] = CaseFigures(m, travel_sway_max={1: 3.0, 2: 3.5, 3: 2.0, 4: 2.5, 5: 2.6}[c],
                             final_sway_pp=0.05, reached_target=c != 1)
    for c, m in change.items():
        out[int(c[1:])] = m
    return out


def by_key(figs) -> dict:
    return {f.key: f.holds for f in evaluate(figs)}


def test_the_papers_own_table_satisfies_its_text_except_where_the_paper_contradicts_itself():
    held = by_key(paper_figures())
    # Table II's arrival sway has case 2 (0.65) above case 3 (0.5) while the text says case 3 is highest
    assert held.pop("arrival_sway_most_3") is False
    assert all(held.values()), [k for k, v in held.items() if not v]


def test_each_claim_fails_when_its_figure_moves():
    base = paper_figures()
    m5 = base[5].metrics
    worse5 = CaseFigures(Metrics(m5.max_overshoot, m5.steady_state_error, 0.01, 6000.0, math.nan, 8.5, 0.0),
                         2.6, 0.05, True)
    held = by_key(paper_figures(c5=worse5))
    assert not held["arrival_sway_4_eq_5"]          # 0.01 vs 0.001 deg: not the same
    assert not held["case5_chattering_free"]        # 6000 A/s is chattering
    assert held["chatter_most_2"]
    m3 = base[3].metrics
    far3 = CaseFigures(Metrics(-0.2, m3.steady_state_error, m3.sway_peak_to_peak, 400.0, math.nan, 14.7, 0.0),
                       2.0, 0.05, True)
    held = by_key(paper_figures(c3=far3))
    assert not held["overshoot_3_4_5_same"] and held["overshoot_most_2"]
