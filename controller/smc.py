"""Anti-sway sliding mode (cases 1, 2), with the DOB (case 4) and the variable-bandwidth filter (case 5)."""
from __future__ import annotations

from controller.base import ControllerBase, ControlOutput, Measurement
from controller.config import ControllerConfig
from controller.dob import DisturbanceObserver, VariableBandwidthLPF
from controller.trajectory import Reference


class AntiSwaySMC(ControllerBase):
    """s_x = c_x e_x + e_x' + k_i int(e_x) - c_theta e_theta                         (23)
    b~ u_x = x_cmd'' - eta_x sgn(s_x) - k_x s_x,  sgn(s) = s / (|s| + delta)         (27), (28)
    then optionally the LPF of eq. (33) on that acceleration reference, and the DOB
    estimate T^ of eq. (32) added to the torque of eq. (22).
    """

    def __init__(self, cfg: ControllerConfig, eta_scale: float = 1.0, dob: bool = False, lpf: bool = False,
                 name: str = "smc"):
        self.eta = cfg.smc.eta_x * eta_scale
        n = cfg.nominal
        self.dob = DisturbanceObserver(cfg.smc.g_m, n.inertia, n.torque_per_amp) if dob else None
        self.lpf = VariableBandwidthLPF(cfg.smc.k_f) if lpf else None
        self.name = name
        super().__init__(cfg)

    def reset(self) -> None:
        super().reset()
        self.integral = 0.0  # int e_x dt [m s]
        if self.dob:
            self.dob.reset()
        if self.lpf:
            self.lpf.reset()

    def _adapt(self, crank_rate: float, t_hat: float, dt: float) -> None:
        """After each period's command, with the crank rate [rad/s] the DOB saw: nothing here (case 7
        adapts its inertia)."""

    def _surface(self, m: Measurement, ref: Reference, dt: float):
        """The estimates, the errors and the sliding function s_x of eq. (23)."""
        g = self.cfg.smc
        q, jac, x, xd, qd, th = self._estimate(m, dt)
        e = x - ref.position
        ed = xd - ref.velocity
        eth = th - ref.sway
        self.integral += e * dt
        s = g.c_x * e + ed + g.k_i * self.integral - g.c_theta * eth            # (23)
        return jac, x, xd, qd, th, e, eth, s

    def _law(self, m: Measurement, ref: Reference, dt: float) -> ControlOutput:
        g = self.cfg.smc
        jac, x, xd, qd, th, e, eth, s = self._surface(m, ref, dt)
        acc = ref.acceleration - self.eta * s / (abs(s) + g.delta) - g.k_x * s  # (27), (28)
        if self.lpf is not None:
            acc = self.lpf.step(acc, s, dt)                                     # (33)
        t_hat = self.dob.update(self.last_current, qd, dt) if self.dob is not None else 0.0  # (32)
        i, sat = self.current_for(acc, jac, t_hat)                             # (16)-(22)
        self._adapt(qd, t_hat, dt)
        return ControlOutput(i, x, xd, th, e, eth, s, acc, t_hat, sat)
