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

# Chattering is current content above this frequency in the travelling phase: 8x the sway mode
# (0.62 Hz) and well above the LSPB's own content, so a controller tracking the move and damping the
# sway puts almost nothing there, while switching (case 2's ~130 Hz) or a filter's ripple does.
CHATTER_HZ = 5.0
# the ablation the integral-term claim compares case 5 with: the same case with k_i = 0
NO_INTEGRAL = "5_no_integral"


def _hf_rms(t: np.ndarray, current: np.ndarray, f_cut: float) -> float:
    """RMS [A] of the current's content above f_cut [Hz] (a sharp FFT high-pass, mean removed)."""
    if current.size < 4:
        return math.nan
    x = current - current.mean()
    spec = np.fft.rfft(x)
    spec[np.fft.rfftfreq(x.size, float(np.median(np.diff(t)))) <= f_cut] = 0.0
    return float(np.sqrt(np.mean(np.fft.irfft(spec, x.size) ** 2)))


@dataclass(frozen=True)
class CaseFigures:
    """What the findings compare, for one case."""
    metrics: Metrics
    travel_sway_dev: float      # max |sway_angle - sway_angle_cmd| in the travelling phase [t0, t_travel] [deg]
    final_sway_pp: float        # sway_angle peak-to-peak over the run's last second [deg]
    reached_target: bool        # |e_x| at the end below 5 % of the travel distance
    travel_chatter: float       # RMS of current_cmd above CHATTER_HZ in the travelling phase [A]

    @classmethod
    def of(cls, data: dict[str, np.ndarray], metrics: Metrics, t0: float, t_travel: float,
           distance: float) -> "CaseFigures":
        t, th = data["time"], np.degrees(data["sway_angle"] - data["sway_angle_cmd"])
        travel = (t >= t0) & (t <= t_travel + 1e-9)
        last = t >= t[-1] - 1.0 + 1e-9
        return cls(metrics, float(np.abs(th[travel]).max()), float(np.ptp(np.degrees(data["sway_angle"][last]))),
                   bool(abs(data["position_error"][-1]) < 0.05 * distance),
                   _hf_rms(t[travel], data["current_cmd"][travel], CHATTER_HZ))


@dataclass(frozen=True)
class Finding:
    key: str
    paper: str          # what Section IV says (quoted or closely paraphrased)
    test: str           # how it is checked here
    measured: str
    holds: bool


def _fig(v: float, unit: str) -> str:
    return f"{v:.3g} {unit}"


def evaluate(c: dict) -> list[Finding]:
    """The findings, on the figures of the five cases (keys 1-5) and case 5 without its integral
    term (key NO_INTEGRAL). Each threshold is the paper's own figure or wording (docs/scenarios.md)."""
    rest = (2, 3, 4, 5)
    m = {k: c[k].metrics for k in (1, 2, 3, 4, 5)}
    ov = {k: abs(v.max_overshoot) for k, v in m.items()}
    sse = {k: abs(v.steady_state_error) for k, v in m.items()}
    pp = {k: v.sway_peak_to_peak for k, v in m.items()}
    tv = {k: v.current_total_variation for k, v in m.items()}
    st = {k: v.sway_settling_time for k, v in m.items()}
    dev = {k: c[k].travel_sway_dev for k in rest}
    hf = {k: c[k].travel_chatter for k in (2, 4, 5)}
    sse_no_i = abs(c[NO_INTEGRAL].metrics.steady_state_error)
    out: list[Finding] = []

    def add(key, paper, test, measured, holds):
        out.append(Finding(key, paper, test, measured, bool(holds)))

    def settle(k):                    # never left the band: settled from the start of the arrival phase
        return 0.0 if math.isnan(st[k]) else st[k]

    def ratio(a, b):
        return a / b if b > 0 else math.inf

    add("case1_fails", "Case 1: the huge error at the end of motion; unsuccessful",
        "case 1 misses the target (|e_x| at the end > 5 % of the travel) and its |SSE| > 5x every other case's",
        f"case 1 SSE {_fig(m[1].steady_state_error, 'm')}, others <= {_fig(max(sse[k] for k in rest), 'm')}",
        not c[1].reached_target and sse[1] > 5 * max(sse[k] for k in rest))
    add("case1_swings", "Case 1: 1.7 deg of arrival swing, the most of all five (Table II)",
        "case 1's arrival sway p-p is the largest of the five cases",
        f"case 1: {pp[1]:.3g} deg, next: {max(pp[k] for k in rest):.3g} deg", pp[1] > max(pp[k] for k in rest))
    add("cases2to5_track", "Case 2 - Case 5 track the command with small sway at the end of motion",
        "cases 2-5 reach the target and their arrival sway p-p is below half of case 1's (Table II: <= 0.38x)",
        "sway p-p " + ", ".join(f"{k}: {pp[k]:.3g}" for k in rest) + f" deg (case 1: {pp[1]:.3g})",
        all(c[k].reached_target and pp[k] < 0.5 * pp[1] for k in rest))
    add("travel_sway_least_3", "Travelling phase: case 3 has the least magnitude [of sway]",
        "case 3's max |sway - sway reference| in the travelling phase is the smallest of cases 2-5",
        "max deviation " + ", ".join(f"{k}: {dev[k]:.3g}" for k in rest) + " deg", dev[3] == min(dev.values()))
    add("travel_sway_most_2", "Travelling phase: case 2 has the highest oscillation",
        "case 2's max |sway - sway reference| in the travelling phase is the largest of cases 2-5",
        f"case 2: {dev[2]:.3g} deg, largest of 2-5: case {max(rest, key=dev.get)}", dev[2] == max(dev.values()))
    add("travel_sway_4_eq_5", "Travelling phase: case 4 and case 5 have the same result",
        "max |sway - sway reference| of cases 4 and 5 within 20 % of each other",
        f"{dev[4]:.3g} vs {dev[5]:.3g} deg", abs(dev[4] - dev[5]) <= 0.2 * max(dev[4], dev[5]))
    add("arrival_sway_most_3", "Arrival phase: the angle from case 3 has the highest oscillation",
        "case 3's arrival sway p-p is the largest of cases 2-5 (Table II itself has case 2 above case 3)",
        f"case 3: {pp[3]:.3g} deg, largest of 2-5: case {max(rest, key=pp.get)}", pp[3] == max(pp[k] for k in rest))
    add("case2_sway_dies_out", "Case 2 has oscillation but it becomes unnoticeable at the end of motion",
        "case 2's sway p-p over the last second < 20 % of its arrival-window p-p",
        f"{c[2].final_sway_pp:.3g} of {pp[2]:.3g} deg", c[2].final_sway_pp < 0.2 * pp[2])
    add("arrival_sway_4_eq_5", "Arrival phase: case 4 and case 5 have the same result (0.001, 0.002 deg)",
        "arrival sway p-p of cases 4 and 5 within a factor 2 of each other (the paper's own pair)",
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
        "largest / smallest |max overshoot| of cases 3-5 <= 1.5 (the paper's own: 1.16)",
        f"ratio {hi / lo:.3g}" if lo > 0 else "a zero overshoot", lo > 0 and hi <= 1.5 * lo)
    add("sse_most_3", "The steady state error from case 3 has the highest value",
        "case 3's |SSE| is the largest of cases 2-5", "|SSE| " + ", ".join(f"{k}: {sse[k]:.2g}" for k in rest) + " m",
        sse[3] == max(sse[k] for k in rest))
    r32 = ratio(sse[3], sse[2])
    add("sse_3_about_2x_2", "[case 3's SSE is] about 2 times higher than case 2",
        "|SSE| case 3 / case 2 in [1, 4] (2 within a factor 2)", f"{r32:.3g}", 1.0 <= r32 <= 4.0)
    r24 = min(ratio(sse[2], sse[k]) for k in (4, 5))
    r24x = max(ratio(sse[2], sse[k]) for k in (4, 5))
    add("sse_2_about_5x_4_5", "Case 2 has steady state error about 5 times higher than case 4 and case 5",
        "|SSE| case 2 / case 4 and case 2 / case 5 both in [2.5, 10] (5 within a factor 2)", f"{r24:.3g} .. {r24x:.3g}",
        2.5 <= r24 and r24x <= 10.0)
    add("integral_reduces_sse", "The steady state error is reduced because of the integral term (case 2, 4 and 5)",
        "case 5's |SSE| is below half of the same case's with k_i = 0",
        f"{sse[5]:.2g} m vs {sse_no_i:.2g} m without", sse[5] < 0.5 * sse_no_i)
    add("chatter_most_2", "Case 2 has the highest chattering due to high switching gain",
        f"case 2's current RMS above {CHATTER_HZ:g} Hz while travelling is the largest of the sliding-mode cases 2, 4, 5",
        "RMS " + ", ".join(f"{k}: {hf[k]:.3g}" for k in (2, 4, 5)) + " A", hf[2] > max(hf[4], hf[5]))
    add("chatter_4_less_but_present", "Case 4 has less magnitude but chattering still occurred",
        f"case 4's current RMS above {CHATTER_HZ:g} Hz while travelling is below case 2's and above 10x case 5's",
        f"{hf[4]:.3g} A (case 2: {hf[2]:.3g}, case 5: {hf[5]:.3g})", 10 * hf[5] < hf[4] < hf[2])
    add("case5_chattering_free", "Case 5 has no chattering as the current input becomes continuous",
        f"case 5's current RMS above {CHATTER_HZ:g} Hz while travelling and its total variation both < 10 % of case 4's",
        f"{hf[5]:.3g} A ({ratio(hf[5], hf[4]):.0%}), TV {tv[5]:.4g} A/s ({ratio(tv[5], tv[4]):.1%})",
        hf[5] < 0.1 * hf[4] and tv[5] < 0.1 * tv[4])
    add("filter_preserves_robustness", "The low pass filter reduces the chattering while it preserves the robustness",
        "case 5's |max overshoot| and |SSE| at most 1.5x case 4's (as 'slightly the same' above)",
        f"overshoot {ratio(ov[5], ov[4]):.3g}x, SSE {ratio(sse[5], sse[4]):.3g}x case 4's",
        ov[5] <= 1.5 * ov[4] and sse[5] <= 1.5 * sse[4])
    add("table2_sse_order", "Table II: |SSE| case 3 > case 2 > cases 4, 5",
        "the same strict order", "|SSE| " + ", ".join(f"{k}: {sse[k]:.2g}" for k in rest) + " m",
        sse[3] > sse[2] > max(sse[4], sse[5]))
    add("table2_sway_order", "Table II: sway p-p cases 2, 3 > cases 4, 5 (0.65, 0.5 > 0.001, 0.002 deg)",
        "min(case 2, case 3) > 2 x max(case 4, case 5)", "sway p-p " + ", ".join(f"{k}: {pp[k]:.3g}" for k in rest),
        min(pp[2], pp[3]) > 2 * max(pp[4], pp[5]))
    add("table2_case1_worst", "Table II: case 1 has the largest overshoot and SSE",
        "case 1's |overshoot| and |SSE| the largest of all five", f"{ov[1]:.3g} m, {sse[1]:.3g} m",
        ov[1] == max(ov.values()) and sse[1] == max(sse.values()))
    add("case5_best", "Conclusions: case 5 has the greatest performance in position error, sway angle and chattering",
        "case 5's |max overshoot|, |SSE| and arrival sway p-p are the smallest of cases 2-5, and it is chattering-free",
        "best of 2-5 in overshoot: case " + str(min(rest, key=ov.get)) + ", SSE: case " + str(min(rest, key=sse.get))
        + ", sway: case " + str(min(rest, key=pp.get)),
        all(min(rest, key=d.get) == 5 for d in (ov, sse, pp)) and next(f.holds for f in out if f.key == "case5_chattering_free"))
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
    """`figures_of(cfg) -> {case: CaseFigures}` runs the five cases and the ablation (hil/offline/simulate.py)."""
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
