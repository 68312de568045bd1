"""Printing Table II and writing a run's time series and plots."""
from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np

from controller.cases import case_title
from hil.offline.metrics import PAPER_TABLE_II, Metrics


def table_ii(rows: dict[int, Metrics]) -> str:
    """Table II beside the paper's, with the chattering, settling and saturation figures; then any notes
    on figures that could not be read as configured."""
    head = (f"{'case':<34} {'overshoot [m]':>20} {'steady-state [m]':>20} {'sway p-p [deg]':>20}"
            f" {'chatter TV [A/s]':>16} {'settle [s]':>10} {'at limit':>8}")
    lines = [head, f"{'':<34} {'sim':>9} {'paper':>10} {'sim':>9} {'paper':>10} {'sim':>9} {'paper':>10}", "-" * len(head)]
    notes = []
    for case, m in rows.items():
        po, ps, pp = (f"{v:>10.3f}" for v in PAPER_TABLE_II[case]) if case in PAPER_TABLE_II else (f"{'-':>10}",) * 3
        settle = "never" if math.isnan(m.sway_settling_time) else f"{m.sway_settling_time:.2f}"
        lines.append(f"{case} {case_title(case)[:32]:<32} {m.max_overshoot:>9.4f} {po} {m.steady_state_error:>9.5f}"
                     f" {ps} {m.sway_peak_to_peak:>9.4f} {pp} {m.current_total_variation:>16.1f}"
                     f" {settle:>10} {m.saturation_share:>8.1%}")
        notes += [f"  case {case}: {n}" for n in m.notes]
    a, b = next(iter(rows.values())).arrival_window if rows else (math.nan, math.nan)
    lines.append(f"sway p-p read in the arrival window [{a:g}, {b:g}] s; 'at limit': share of the cycles from t0 "
                 "with the current command at controller.current_limit")
    return "\n".join(lines + notes)


def write_csv(path: Path, data: dict[str, np.ndarray]) -> None:
    cols = list(data)
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(cols)
        w.writerows(zip(*(np.asarray(data[c]).tolist() for c in cols)))


def read_csv(path: Path) -> dict[str, np.ndarray]:
    with open(path, newline="") as f:
        r = csv.reader(f)
        cols = next(r)
        rows = [[float(v) for v in row] for row in r]
    arr = np.array(rows) if rows else np.empty((0, len(cols)))
    return {c: arr[:, j] for j, c in enumerate(cols)}


def timing_text(t: dict) -> str:
    """The loop's timing figures from result.json, as a few lines."""
    def q(d, keys):
        return "  ".join(f"{k} {d[k]:.1f}" if d.get(k) is not None else f"{k} -" for k in keys)
    lines = [f"timing ({t['mode']}, {t['rate_hz']:g} Hz, {t['cycles']} cycles in {t.get('wall_s') or 0:.2f} s):"]
    if t["mode"] == "realtime":
        lines.append(f"  wake-up jitter [us]: {q(t['wake_jitter_us'], ('median', 'p99', 'p99.9', 'max'))}"
                     f"   overruns {t['overruns']}")
    if t.get("stop_cycle_wake_jitter_us") is not None:
        lines.append(f"  the cycle that found the stop woke {t['stop_cycle_wake_jitter_us']:.1f} us late")
    lines.append(f"  cycle compute [us]:  {q(t['compute_us'], ('median', 'p99', 'max'))}")
    lines.append(f"  command->answer latency [us]: {q(t['latency_us'], ('median', 'p99', 'max'))}"
                 f"   ({t['latency_us']['measured']} answers)")
    return "\n".join(lines)


def frames_text(result: dict) -> str:
    rej = {k: v for k, v in result["frames_rejected"].items() if v}
    return (f"frames: {result['frames_accepted']} accepted, {result['frames_lost']} lost, "
            f"rejected {sum(rej.values())}" + (f" {rej}" if rej else "") +
            f", {result['bus_log'].get('file', 'bus.log')} {result['bus_log']['frames_written']} frames"
            + ("" if result["bus_log"]["complete"] else f" (INCOMPLETE: {result['bus_log']})"))
