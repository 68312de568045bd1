"""The paper's Section IV findings and Table II ordering as checked claims. Pure.

Each finding is a sentence of Section IV turned into a test on the five cases' runs, with the
threshold that makes a loose phrase ("slightly the same", "about 2 times") checkable stated next to
it. `evaluate` gives holds / does not hold with the measured figures; `robustness` repeats that over
a small grid of perturbed scenarios (`hil simulate --case all --findings --robustness`).

Sign convention: e_x = x - x_cmd (paper-notes 5), so a negative overshoot or steady-state error is a
trolley behind its command. The paper's Table II has cases 2-5 negative and case 1 positive (0.7 m,
0.2 m) although its text says case 1 falls short of the target ("the huge error at the end of motion"):
its case-1 row is read as a magnitude. Overshoot, steady-state error and sway comparisons below use
magnitudes.
"""
from __future__ import annotations

import math
import random
from dataclasses import dataclass, replace
from typing import Callable

import numpy as np

from hil.offline.metrics import Metrics

@dataclass(frozen=True)
class CaseFigures:
    """What the findings compare, for one case."""
    metrics: Metrics
    travel_sway_max: float      # max |sway_angle| in the travelling phase [t0, t_travel] [deg]
    final_sway_pp: float        # sway_angle peak-to-peak over the run's last second [deg]
    reached_target: bool        # |e_x| at the end below 5 % of the travel distance

    @classmethod
    def of(cls, data: dict[str, np.ndarray], metrics: Metrics, t0: float, t_travel: float,
           distance: float) -> "CaseFigures":
        t, th = data["time"], np.degrees(data["sway_angle"])
        travel = (t >= t0) & (t <= t_travel + 1e-9)
        last = t >= t[-1] - 1.0 + 1e-9
        return cls(metrics, float(np.abs(th[travel]).max()), float(np.ptp(th[last])),
                   bool(abs(data["position_error"][-1]) < 0.05 * distance))


@dataclass(frozen=True)
class Finding:
    key: str
    paper: str          # what Section IV says (quoted or closely paraphrased)
    test: str           # how it is checked here
    measured: str
    holds: bool


def _fig(v: float, unit: str) -> str:
    return f"{v:.3g} {unit}"


def evaluate(c: dict[int, CaseFigures]) -> list[Finding]:
    """The findings, on the figures of all five cases."""
    m = {k: v.metrics for k, v in c.items()}
    ov = {k: abs(v.max_overshoot) for k, v in m.items()}
    sse = {k: abs(v.steady_state_error) for k, v in m.items()}
    pp = {k: v.sway_peak_to_peak for k, v in m.items()}
    tv = {k: v.current_total_variation for k, v in m.items()}
    st = {k: v.sway_settling_time for k, v in m.items()}
    trav = {k: v.travel_sway_max for k, v in c.items()}
    rest = (2, 3, 4, 5)
    out: list[Finding] = []

    def add(key, paper, test, measured, holds):
        out.append(Finding(key, paper, test, measured, bool(holds)))

    def settle(k):                    # never left the band: settled from the start of the arrival phase
        return 0.0 if math.isnan(st[k]) else st[k]

    add("case1_fails", "Case 1: the huge error at the end of motion; unsuccessful",
        "case 1 misses the target (|e_x| at the end > 5 % of the travel) and its |SSE| > 5x every other case's",
        f"case 1 SSE {_fig(m[1].steady_state_error, 'm')}, others <= {_fig(max(sse[k] for k in rest), 'm')}",
        not c[1].reached_target and sse[1] > 5 * max(sse[k] for k in rest))
    add("case1_swings", "Case 1: 1.7 deg of arrival swing (Table II)",
        "case 1 arrival sway p-p within a factor 2 of 1.7 deg",
        _fig(pp[1], "deg"), 0.85 <= pp[1] <= 3.4)
    add("cases2to5_track", "Case 2 - Case 5 track the command with small sway at the end of motion",
        "cases 2-5 reach the target and their arrival sway p-p < 1 deg",
        "sway p-p " + ", ".join(f"{k}: {pp[k]:.3g}" for k in rest) + " deg",
        all(c[k].reached_target and pp[k] < 1.0 for k in rest))
    add("travel_sway_least_3", "Travelling phase: case 3 has the least magnitude [of sway]",
        "case 3's max |sway| in the travelling phase is the smallest of cases 2-5",
        "max |sway| " + ", ".join(f"{k}: {trav[k]:.3g}" for k in rest) + " deg",
        trav[3] == min(trav[k] for k in rest))
    add("travel_sway_most_2", "Travelling phase: case 2 has the highest oscillation",
        "case 2's max |sway| in the travelling phase is the largest of cases 2-5",
        f"case 2: {trav[2]:.3g} deg, largest of 2-5: case {max(rest, key=trav.get)}",
        trav[2] == max(trav[k] for k in rest))
    add("travel_sway_4_eq_5", "Travelling phase: case 4 and case 5 have the same result",
        "max |sway| of cases 4 and 5 within 20 % of each other",
        f"{trav[4]:.3g} vs {trav[5]:.3g} deg", abs(trav[4] - trav[5]) <= 0.2 * max(trav[4], trav[5]))
    add("arrival_sway_most_3", "Arrival phase: the angle from case 3 has the highest oscillation",
        "case 3's arrival sway p-p is the largest of cases 2-5 (Table II itself has case 2 above case 3)",
        f"case 3: {pp[3]:.3g} deg, largest of 2-5: case {max(rest, key=pp.get)}", pp[3] == max(pp[k] for k in rest))
    add("case2_sway_dies_out", "Case 2 has oscillation but it becomes unnoticeable at the end of motion",
        "case 2's sway p-p over the last second < 0.1 deg",
        _fig(c[2].final_sway_pp, "deg"), c[2].final_sway_pp < 0.1)
    add("arrival_sway_4_eq_5", "Arrival phase: case 4 and case 5 have the same result (0.001, 0.002 deg)",
        "arrival sway p-p of cases 4 and 5 within a factor 2 of each other",
        f"{pp[4]:.3g} vs {pp[5]:.3g} deg", max(pp[4], pp[5]) <= 2 * min(pp[4], pp[5]))
    add("fastest_convergence_4_5", "Cases 4 and 5 have the fastest convergence [of the sway]",
        "sway settling time (|sway| inside the settling band for good) of 4 and 5 below those of 2 and 3",
        "settled at " + ", ".join(f"{k}: {settle(k):.2f}" for k in rest) + " s",
        max(settle(4), settle(5)) < min(settle(2), settle(3)))
    add("overshoot_most_2", "Travelling phase: case 2 has the highest maximum overshoot",
        "case 2's |max overshoot| is the largest of cases 2-5",
        "|overshoot| " + ", ".join(f"{k}: {ov[k]:.3g}" for k in rest) + " m", ov[2] == max(ov[k] for k in rest))
    lo, hi = min(ov[k] for k in (3, 4, 5)), max(ov[k] for k in (3, 4, 5))
    add("overshoot_3_4_5_same", "Case 3, 4 and 5 have slightly the same maximum overshoot (0.022, 0.019, 0.020 m)",
        "largest / smallest |max overshoot| of cases 3-5 <= 1.5",
        f"ratio {hi / lo:.3g}" if lo > 0 else "a zero overshoot", lo > 0 and hi <= 1.5 * lo)
    add("sse_most_3", "The steady state error from case 3 has the highest value",
        "case 3's |SSE| is the largest of cases 2-5", "|SSE| " + ", ".join(f"{k}: {sse[k]:.2g}" for k in rest) + " m",
        sse[3] == max(sse[k] for k in rest))
    r32 = sse[3] / sse[2] if sse[2] > 0 else math.inf
    add("sse_3_about_2x_2", "[case 3's SSE is] about 2 times higher than case 2",
        "|SSE| case 3 / case 2 in [1, 4]", f"{r32:.3g}", 1.0 <= r32 <= 4.0)
    r24 = min(sse[2] / sse[k] if sse[k] > 0 else math.inf for k in (4, 5))
    r24x = max(sse[2] / sse[k] if sse[k] > 0 else math.inf for k in (4, 5))
    add("sse_2_about_5x_4_5", "Case 2 has steady state error about 5 times higher than case 4 and case 5",
        "|SSE| case 2 / case 4 and case 2 / case 5 both in [2.5, 10]", f"{r24:.3g} .. {r24x:.3g}",
        2.5 <= r24 and r24x <= 10.0)
    add("chatter_most_2", "Case 2 has the highest chattering due to high switching gain",
        "case 2's current total variation is the largest of the sliding-mode cases 2, 4, 5",
        "TV " + ", ".join(f"{k}: {tv[k]:.4g}" for k in (2, 4, 5)) + " A/s", tv[2] > max(tv[4], tv[5]))
    add("chatter_4_less_but_present", "Case 4 has less magnitude but chattering still occurred",
        "case 4's TV below case 2's and above 10x case 5's", f"{tv[4]:.4g} A/s (case 5: {tv[5]:.4g})",
        tv[5] * 10 < tv[4] < tv[2])
    add("case5_chattering_free", "Case 5 has no chattering as the current input becomes continuous",
        "case 5's current total variation < 5 % of case 4's",
        f"TV {tv[5]:.4g} A/s ({tv[5] / tv[4]:.1%} of case 4's)", tv[5] < 0.05 * tv[4])
    add("table2_sse_order", "Table II: |SSE| case 3 > case 2 > cases 4, 5",
        "the same strict order", "|SSE| " + ", ".join(f"{k}: {sse[k]:.2g}" for k in rest) + " m",
        sse[3] > sse[2] > max(sse[4], sse[5]))
    add("table2_sway_order", "Table II: sway p-p cases 2, 3 > cases 4, 5 (0.65, 0.5 > 0.001, 0.002 deg)",
        "min(case 2, case 3) > 2 x max(case 4, case 5)", "sway p-p " + ", ".join(f"{k}: {pp[k]:.3g}" for k in rest),
        min(pp[2], pp[3]) > 2 * max(pp[4], pp[5]))
    add("table2_case1_worst", "Table II: case 1 has the largest overshoot and SSE",
        "case 1's |overshoot| and |SSE| the largest of all five", f"{ov[1]:.3g} m, {sse[1]:.3g} m",
        ov[1] == max(ov.values()) and sse[1] == max(sse.values()))
    return out


def findings_table(findings: list[Finding]) -> str:
    """Markdown: one row per finding."""
    rows = ["| finding (Section IV) | checked as | measured | holds |", "|---|---|---|---|"]
    def cell(s: str) -> str:
        return s.replace("|", "\\|")
    rows += [f"| {cell(f.paper)} | {cell(f.test)} | {cell(f.measured)} | {'yes' if f.holds else '**no**'} |"
             for f in findings]
    held = sum(f.holds for f in findings)
    rows.append(f"\n{held} of {len(findings)} hold.")
    return "\n".join(rows)


# --- robustness ---------------------------------------------------------------------------------

# The scenario parameters the grid moves (section, key), each by +-20 %.
PERTURBED = (("rig", "trolley_mass"), ("rig", "trolley_damping"), ("rig", "coulomb_friction"),
             ("rig", "static_friction"), ("rig", "stribeck_velocity"), ("disturbances", "actuator_torque"))


def perturbations(cfg, scale: float = 0.2, n_random: int = 12, seed: int = 1) -> list[dict[tuple[str, str], float]]:
    """One-at-a-time -scale / +scale for each parameter, then n_random points uniform in the box."""
    base = {k: getattr(getattr(cfg, k[0]), k[1]) for k in PERTURBED}
    pts = []
    for k in PERTURBED:
        for f in (1 - scale, 1 + scale):
            pts.append({**base, k: base[k] * f})
    rng = random.Random(seed)
    for _ in range(n_random):
        pts.append({k: v * rng.uniform(1 - scale, 1 + scale) for k, v in base.items()})
    return pts


def perturbed(cfg, point: dict[tuple[str, str], float]):
    rig = replace(cfg.rig, **{k: v for (s, k), v in point.items() if s == "rig"})
    dist = replace(cfg.disturbances, **{k: v for (s, k), v in point.items() if s == "disturbances"})
    return replace(cfg, rig=rig, disturbances=dist)


@dataclass(frozen=True)
class Robustness:
    points: int
    all_hold: int                    # points where every finding that holds at nominal holds
    per_finding: dict[str, int]      # points where each finding holds


def robustness(cfg, figures_of: Callable, nominal: list[Finding], scale: float = 0.2, n_random: int = 12,
               progress=lambda i, n: None) -> Robustness:
    """`figures_of(cfg) -> {case: CaseFigures}` runs the five cases (hil/offline/simulate.py)."""
    keys = [f.key for f in nominal if f.holds]
    pts = perturbations(cfg, scale, n_random)
    per = {f.key: 0 for f in nominal}
    all_ok = 0
    for i, p in enumerate(pts):
        res = {f.key: f.holds for f in evaluate(figures_of(perturbed(cfg, p)))}
        for k, v in res.items():
            per[k] += v
        all_ok += all(res[k] for k in keys)
        progress(i + 1, len(pts))
    return Robustness(len(pts), all_ok, per)
