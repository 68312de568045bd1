"""What every controller shares: the measurement it gets, the command it returns,
state estimation from the raw sensors, and the conversion of a trolley
acceleration reference into motor current (eqs. 16-22).

Controllers are pure: no I/O, no clocks. `step()` runs in the control cycle.
"""
from __future__ import annotations

from dataclasses import dataclass

from controller.config import ControllerConfig
from controller.linkage import Linkage
from controller.trajectory import Reference


@dataclass(frozen=True)
class Measurement:
    crank_angle: float    # q, absolute crank angle [rad] (the device backend converts its counts)
    sway_angle: float     # theta, PSD angle [rad]


@dataclass(frozen=True)
class ControlOutput:
    current_cmd: float           # saturated motor current command [A]
    trolley_position: float      # x [m]
    trolley_velocity: float      # x_dot estimate [m/s]
    sway_angle: float            # theta [rad]
    position_error: float        # e_x = x - x_cmd [m]
    sway_error: float            # e_theta = theta - theta_cmd [rad]
    sliding: float               # s_x, eq. (23) (0 for case 3)
    accel_ref: float             # trolley acceleration reference after any filter [m/s^2]
    disturbance_estimate: float  # T_dis^ of eq. (32) [N m] (0 without DOB)
    saturated: bool              # the current command hit current_limit


class ControllerBase:
    """Estimator + eq. (16)-(22) conversion; subclasses implement `_law`."""

    name = "base"

    def __init__(self, cfg: ControllerConfig):
        self.cfg = cfg
        n = cfg.nominal
        self.linkage = Linkage(n.l1, n.l2)
        self.reset()

    def reset(self) -> None:
        self.inertia = self.cfg.nominal.inertia   # M~ of eq. (22) [kg m^2]; case 7 adapts it
        self._first = True
        self._x_prev = 0.0
        self._q_prev = 0.0
        self._th_prev = 0.0
        self.last_current = 0.0

    def _estimate(self, m: Measurement, dt: float):
        """Crank angle, J, x, x_dot, crank rate, theta from the measurements."""
        q = m.crank_angle
        x, jac = self.linkage.position_and_jacobian(q)
        th = m.sway_angle
        if self._first:
            self._first = False
            self._x_prev, self._q_prev, self._th_prev = x, q, th
        # Plain backward differences: one encoder count per period is the paper's chattering source (notes 10).
        xd = (x - self._x_prev) / dt
        qd = (q - self._q_prev) / dt
        self._x_prev, self._q_prev, self._th_prev = x, q, th
        return q, jac, x, xd, qd, th

    def current_for(self, accel_ref: float, jac: float, t_dis_hat: float) -> tuple[float, bool]:
        """Eq. (16)-(22): theta_ref'' = x_ref'' / J; I = (M~ theta_ref'' + T^) / (G_r K_t~), saturated."""
        n = self.cfg.nominal
        i = (self.inertia * accel_ref / jac + t_dis_hat) / n.torque_per_amp
        lim = self.cfg.current_limit
        if i > lim:
            return lim, True
        if i < -lim:
            return -lim, True
        return i, False

    def step(self, m: Measurement, ref: Reference, dt: float) -> ControlOutput:
        """One control period: measurement at t, reference at t, period dt [s] -> command for [t, t+dt)."""
        out = self._law(m, ref, dt)
        self.last_current = out.current_cmd
        return out

    def _law(self, m: Measurement, ref: Reference, dt: float) -> ControlOutput:  # pragma: no cover
        raise NotImplementedError
