"""Table II metrics (Section IV) and the chattering / settling figures, from a recorded run. Pure."""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

# Table II of the paper: (maximum overshoot [m], steady-state error [m], swing peak-to-peak [deg]).
PAPER_TABLE_II = {
    1: (0.7, 0.2, 1.7),
    2: (-0.376, -0.005, 0.65),
    3: (-0.022, -0.01, 0.5),
    4: (-0.019, -0.001, 0.001),
    5: (-0.02, 0.001, 0.002),
}

SWAY_SETTLE_BAND_DEG = 0.05   # sway settled once |theta| stays inside this band [deg]
STEADY_WINDOW_S = 1.0         # steady-state error = mean e_x over the last second of the arrival phase
CHATTER_CUTOFF_HZ = 20.0      # current content above this counts as chattering


@dataclass(frozen=True)
class Metrics:
    max_overshoot: float          # signed peak of e_x in the travelling phase [m]
    steady_state_error: float     # mean e_x over the last STEADY_WINDOW_S [m]
    sway_peak_to_peak: float      # theta peak-to-peak in [10 s, 15 s] [deg]
    current_total_variation: float  # sum |dI| per second over [t0, end] [A/s]
    current_hf_rms: float         # RMS of the current above CHATTER_CUTOFF_HZ, in [t0, end] [A]
    sway_settling_time: float     # last time |theta| > band, after the travelling phase [s] (nan: never left it)

    def as_dict(self) -> dict:
        return asdict(self)


def compute_metrics(t: np.ndarray, position_error: np.ndarray, sway_angle: np.ndarray, current: np.ndarray,
                    t0: float, t_travel: float, sway_window: tuple[float, float] = (10.0, 15.0)) -> Metrics:
    t = np.asarray(t, float)
    e = np.asarray(position_error, float)
    th = np.degrees(np.asarray(sway_angle, float))
    i = np.asarray(current, float)
    travel = (t >= t0) & (t <= t_travel)
    k = np.argmax(np.abs(e[travel])) if travel.any() else None
    overshoot = float(e[travel][k]) if k is not None else math.nan
    steady = t >= t[-1] - STEADY_WINDOW_S + 1e-9
    sw = (t >= sway_window[0]) & (t <= sway_window[1] + 1e-9)
    pp = float(th[sw].max() - th[sw].min()) if sw.any() else math.nan
    active = t >= t0
    ia = i[active]
    span = float(t[active][-1] - t[active][0]) if active.sum() > 1 else math.nan
    tv = float(np.abs(np.diff(ia)).sum() / span) if span > 0 else math.nan
    hf = math.nan
    if ia.size > 1:
        dt = float(np.median(np.diff(t)))
        a = 1.0 - math.exp(-2.0 * math.pi * CHATTER_CUTOFF_HZ * dt)
        lp = np.empty_like(ia)
        y = ia[0]
        for n, v in enumerate(ia):       # first-order low-pass, then RMS of what it removed
            y += a * (v - y)
            lp[n] = y
        hf = float(np.sqrt(np.mean((ia - lp) ** 2)))
    after = t >= t_travel
    outside = np.nonzero(np.abs(th[after]) > SWAY_SETTLE_BAND_DEG)[0]
    settle = float(t[after][outside[-1]]) if outside.size else math.nan
    return Metrics(overshoot, float(e[steady].mean()), pp, tv, hf, settle)
