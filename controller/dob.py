"""Trolley/actuator disturbance observer (eqs. 31-32) and the variable-bandwidth LPF (eq. 33)."""
from __future__ import annotations

import math


class DisturbanceObserver:
    """T^ = g_m/(s+g_m) (G_r K_t I + g_m M q_dot) - g_m M q_dot  (eq. 32, pseudo-derivative form).

    Needs the crank velocity only, no acceleration. The low-pass is discretised
    exactly (zero-order hold), so any g_m * dt is stable.
    """

    def __init__(self, g_m: float, inertia: float, torque_per_amp: float):
        self.g_m, self.inertia, self.torque_per_amp = g_m, inertia, torque_per_amp
        self.reset()

    def reset(self) -> None:
        self._z = None          # LPF state
        self._dt, self._a = None, 0.0
        self._u_prev = 0.0      # LPF input of the previous period
        self.estimate = 0.0     # T_dis^ [N m]

    def update(self, current_applied: float, crank_rate: float, dt: float) -> float:
        """`current_applied` [A] was held over the last period; `crank_rate` [rad/s] is measured now."""
        gm_M_qd = self.g_m * self.inertia * crank_rate
        if self._z is None:
            self._z = gm_M_qd   # start with T^ = 0
        else:
            if dt != self._dt:
                self._dt, self._a = dt, math.exp(-self.g_m * dt)
            self._z = self._a * self._z + (1.0 - self._a) * self._u_prev
        self._u_prev = self.torque_per_amp * current_applied + gm_M_qd
        self.estimate = self._z - gm_M_qd
        return self.estimate


class VariableBandwidthLPF:
    """y' = g_f (u - y), g_f = k_f |s| (eq. 33), discretised exactly: y += (1 - exp(-g_f dt)) (u - y).

    Forward Euler would be unstable once g_f dt > 2 (paper-notes 9).
    """

    def __init__(self, k_f: float):
        self.k_f = k_f
        self.reset()

    def reset(self) -> None:
        self.y = 0.0
        self.cutoff = 0.0  # last g_f [rad/s]

    def step(self, u: float, s: float, dt: float) -> float:
        self.cutoff = self.k_f * abs(s)
        self.y += (1.0 - math.exp(-self.cutoff * dt)) * (u - self.y)
        return self.y
