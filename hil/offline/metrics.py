"""Table II metrics (Section IV) and the chattering / settling / saturation figures, from a recorded run. Pure.

The paper's experiment lasts 15 s; its trolley arrives at 5.4 s and Table II's swing is read in the
arrival window [10, 15] s. Here that window is the last `arrival_window_s` (5 s) of the run, never
before the trolley arrives, so the paper's run gets exactly [10, 15] s and any other duration or
trajectory gets a window derived from its own timing. A figure that cannot be computed is NaN with a
note saying why (Metrics.notes), never silently.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, fields

import numpy as np

from controller.cases import CASES
from controller.errors import require

# Table II of the paper, from the case registry: (maximum overshoot [m], steady-state error [m], swing p-p [deg]).
PAPER_TABLE_II = {n: c.paper_table_ii for n, c in CASES.items() if c.paper_table_ii is not None}


@dataclass(frozen=True)
class MetricsConfig:
    """How the figures are measured ([metrics] in the TOML)."""
    arrival_window_s: float = 5.0     # sway p-p over the run's last this many s, not before t_travel: [10, 15] s for the paper
    steady_window_s: float = 1.0      # steady-state error = mean position error over the run's last this many s
    chatter_cutoff_hz: float = 20.0   # current content above this counts as chattering (current_hf_rms)
    settle_band_deg: float = 0.05     # sway settled once |sway_angle| stays inside this band [deg]

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            require(isinstance(v, (int, float)) and math.isfinite(v) and v > 0, f"metrics.{f.name}", v,
                    "must be a finite number > 0")

    def arrival_window(self, t_travel: float, t_end: float) -> tuple[float, float]:
        """[start, end] [s] of the arrival window of a run that ends at t_end."""
        return max(t_travel, t_end - self.arrival_window_s), t_end


@dataclass(frozen=True)
class Metrics:
    max_overshoot: float          # signed peak of the position error in the travelling phase [t0, t_travel] [m]
    steady_state_error: float     # mean position error over the run's last steady_window_s [m]
    sway_peak_to_peak: float      # sway_angle peak-to-peak in the arrival window [deg]
    current_total_variation: float  # sum |dI| per second over [t0, end] [A/s]
    current_hf_rms: float         # RMS of the current above chatter_cutoff_hz, in [t0, end] [A]
    sway_settling_time: float     # last time |sway_angle| > band, after the travelling phase [s] (nan: never left it)
    saturation_share: float       # fraction of the cycles in [t0, end] with |current_cmd| at the current limit
    arrival_window: tuple[float, float] = (math.nan, math.nan)   # where sway_peak_to_peak was read [s]
    notes: tuple[str, ...] = field(default=())                  # why a figure is NaN, or was read differently

    def as_dict(self) -> dict:
        """The numeric figures (result.json "metrics")."""
        d = asdict(self)
        del d["notes"], d["arrival_window"]
        return d


def compute_metrics(t: np.ndarray, position_error: np.ndarray, sway_angle: np.ndarray, current: np.ndarray,
                    t0: float, t_travel: float, current_limit: float = math.inf,
                    cfg: MetricsConfig = MetricsConfig()) -> Metrics:
    """t [s], position_error e_x = x - x_cmd [m], sway_angle [rad], current = current_cmd [A]; t0 / t_travel: the
    trajectory's start and the end of its travelling phase [s]; current_limit [A] for the saturation share."""
    t = np.asarray(t, float)
    e = np.asarray(position_error, float)
    th = np.degrees(np.asarray(sway_angle, float))
    i = np.asarray(current, float)
    notes: list[str] = []
    if t.size == 0:
        nan = math.nan
        return Metrics(nan, nan, nan, nan, nan, nan, nan, notes=("no samples recorded",))
    t_end = float(t[-1])
    eps = 1e-9                        # window edges are sample times written with 17 digits
    travel = (t >= t0) & (t <= t_travel + eps)
    if travel.any():
        k = int(np.argmax(np.abs(e[travel])))
        overshoot = float(e[travel][k])
    else:
        overshoot = math.nan
        notes.append(f"max_overshoot: no sample in the travelling phase [{t0:g}, {t_travel:g}] s (run ends at {t_end:g} s)")
    steady = t >= t_end - cfg.steady_window_s + eps
    sse = float(e[steady].mean())
    a, b = cfg.arrival_window(t_travel, t_end)
    sw = (t >= a - eps) & (t <= b + eps)
    if b - a < cfg.arrival_window_s - eps:
        notes.append(f"sway_peak_to_peak: the run ends {t_end - t_travel:.3g} s after the trolley arrives, so the "
                     f"arrival window is [{a:g}, {b:g}] s, shorter than metrics.arrival_window_s = {cfg.arrival_window_s:g} s")
    if np.count_nonzero(sw) >= 2:
        pp = float(th[sw].max() - th[sw].min())
    else:
        pp = math.nan
        notes.append(f"sway_peak_to_peak: fewer than 2 samples in the arrival window [{a:g}, {b:g}] s "
                     f"(the run ends at {t_end:g} s, the trolley arrives at {t_travel:g} s)")
    active = t >= t0
    ia = i[active]
    span = float(t[active][-1] - t[active][0]) if ia.size > 1 else 0.0
    tv = float(np.abs(np.diff(ia)).sum() / span) if span > 0 else math.nan
    hf = math.nan
    if ia.size > 1:
        dt = float(np.median(np.diff(t)))
        alpha = 1.0 - math.exp(-2.0 * math.pi * cfg.chatter_cutoff_hz * dt)
        lp = np.empty_like(ia)
        y = ia[0]
        for n, v in enumerate(ia):       # first-order low-pass, then RMS of what it removed
            y += alpha * (v - y)
            lp[n] = y
        hf = float(np.sqrt(np.mean((ia - lp) ** 2)))
    else:
        notes.append(f"current_total_variation, current_hf_rms: fewer than 2 samples after t0 = {t0:g} s")
    sat = float(np.mean(np.abs(ia) >= current_limit * (1 - 1e-6))) if ia.size else math.nan
    after = t >= t_travel
    outside = np.nonzero(np.abs(th[after]) > cfg.settle_band_deg)[0]
    settle = float(t[after][outside[-1]]) if outside.size else math.nan
    return Metrics(overshoot, sse, pp, tv, hf, settle, sat, (a, b), tuple(notes))
