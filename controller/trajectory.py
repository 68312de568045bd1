"""Reference trajectory: LSPB travelling phase, arrival phase, model-following sway reference.

The trolley follows a trapezoidal velocity (linear segments with parabolic
blends) from t0; the sway reference integrates eq. (2) along the commanded
acceleration (Lee's model-following reference) and is zero in the arrival
phase (paper-notes 4: a reference that keeps swinging would be tracked).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from controller.config import NominalParams, TrajectoryConfig


@dataclass(frozen=True)
class Reference:
    position: float      # x_cmd [m]
    velocity: float      # [m/s]
    acceleration: float  # [m/s^2]
    sway: float          # theta_cmd [rad]
    sway_rate: float     # [rad/s]


class Trajectory:
    """Pure function of time, with the sway reference tabulated once at construction."""

    TABLE_DT = 1.0e-4  # sway-reference integration step [s]

    def __init__(self, cfg: TrajectoryConfig, nominal: NominalParams = NominalParams()):
        self.cfg = cfg
        self.a_up = cfg.v_max / cfg.t_ramp_up
        self.a_down = cfg.v_max / cfg.t_ramp_down
        self._t1 = cfg.t0 + cfg.t_ramp_up
        self._t2 = self._t1 + cfg.t_cruise
        self._t3 = self._t2 + cfg.t_ramp_down
        self._build_sway_table(nominal.rope_length, nominal.gravity)

    def lspb(self, t: float) -> tuple[float, float, float]:
        """(position, velocity, acceleration) of the trolley command at time t [s]."""
        c = self.cfg
        x0 = c.start_position
        if t <= c.t0:
            return x0, 0.0, 0.0
        if t <= self._t1:
            u = t - c.t0
            return x0 + 0.5 * self.a_up * u * u, self.a_up * u, self.a_up
        d1 = 0.5 * c.v_max * c.t_ramp_up
        if t <= self._t2:
            u = t - self._t1
            return x0 + d1 + c.v_max * u, c.v_max, 0.0
        d2 = d1 + c.v_max * c.t_cruise
        if t <= self._t3:
            u = t - self._t2
            return x0 + d2 + c.v_max * u - 0.5 * self.a_down * u * u, c.v_max - self.a_down * u, -self.a_down
        return c.end_position, 0.0, 0.0

    def _build_sway_table(self, l: float, g: float) -> None:
        """Integrate l th'' + cos(th) x_cmd'' + g sin(th) = 0 (eq. 2) with RK4 over the travelling phase."""
        h = self.TABLE_DT
        n = int(math.ceil(self._t3 / h)) + 1
        th = np.zeros(n)
        thd = np.zeros(n)
        a, b = 0.0, 0.0
        f = lambda t, x, v: -(math.cos(x) * self.lspb(t)[2] + g * math.sin(x)) / l  # noqa: E731
        for k in range(n - 1):
            t = k * h
            k1x, k1v = b, f(t, a, b)
            k2x, k2v = b + 0.5 * h * k1v, f(t + 0.5 * h, a + 0.5 * h * k1x, b + 0.5 * h * k1v)
            k3x, k3v = b + 0.5 * h * k2v, f(t + 0.5 * h, a + 0.5 * h * k2x, b + 0.5 * h * k2v)
            k4x, k4v = b + h * k3v, f(t + h, a + h * k3x, b + h * k3v)
            a += h * (k1x + 2 * k2x + 2 * k3x + k4x) / 6
            b += h * (k1v + 2 * k2v + 2 * k3v + k4v) / 6
            th[k + 1], thd[k + 1] = a, b
        self._sway = th.tolist()
        self._sway_rate = thd.tolist()

    def sample(self, t: float) -> Reference:
        x, v, acc = self.lspb(t)
        if not self.cfg.sway_reference or t >= self._t3 or t <= 0.0:
            return Reference(x, v, acc, 0.0, 0.0)
        u = t / self.TABLE_DT
        k = int(u)
        w = u - k
        th = self._sway[k] + w * (self._sway[k + 1] - self._sway[k])
        thd = self._sway_rate[k] + w * (self._sway_rate[k + 1] - self._sway_rate[k])
        return Reference(x, v, acc, th, thd)
