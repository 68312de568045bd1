"""Case 7: case 5 (filtered sliding mode + DOB) with the DOB's nominal inertia adapted on line.

The paper's Section V: "applying adaptive DOB to enhance the tracking error performance". The DOB
(eq. 32) lumps everything the nominal model misses into T^: with a true crank inertia M and the
model's M^, T^ = LPF_gm(T_slow + (M - M^) q_dot'') (LPF_gm = gm / (s + gm)). So the inertia error
enters T^ through the regressor phi = LPF_gm(q_dot'') = gm (q_dot - LPF_gm(q_dot)), which needs the
crank rate only and is formed with the DOB's own discretisation. The slow part (drag, friction) is
taken off both sides by the same high-pass, HP = 1 - LPF_slow at `slow_cutoff_hz`, and M^ follows a
gradient law with leakage and projection:

    r = HP(T^) ~ (M - M^) HP(phi) + w,    M^' = gamma r HP(phi) - sigma (M^ - M~),    M^ in [min, max] x M~

With r linear in M - M^ through the same filtered regressor, V = (M - M^)^2 / (2 gamma) gives
V' = -(M - M^)^2 HP(phi)^2 + ... <= 0 up to the residual w and the leakage, so M^ stays bounded
(projection, sigma-modification) and converges while the trolley accelerates (Ioannou & Sun,
Robust Adaptive Control, 1996, ch. 8.5; Slotine & Li, Applied Nonlinear Control, 1991, ch. 8).
What w holds matters: a disturbance that steps with an acceleration step (on `paper` the drag
starts with the move) has the same filtered shape as an inertia error and is learnt as one
(docs/controllers.md). Gains: `[controller.adob]`.
"""
from __future__ import annotations

import math

from controller.config import ControllerConfig
from controller.smc import AntiSwaySMC


class AdaptiveDobSMC(AntiSwaySMC):
    def __init__(self, cfg: ControllerConfig, name: str = "case7"):
        super().__init__(cfg, dob=True, lpf=True, name=name)

    def reset(self) -> None:
        super().reset()
        self.dob.inertia = self.inertia     # the nominal M~ again
        self._rate_lp = None        # LPF_gm(q_dot), with the DOB's discretisation [rad/s]
        self._rate_prev = 0.0
        self._t_slow = 0.0          # LPF_slow(T^) [N m]
        self._phi_slow = 0.0        # LPF_slow(phi) [rad/s^2]
        self._a_slow = self._a_dob = None

    def _adapt(self, crank_rate: float, t_hat: float, dt: float) -> None:
        g, m0, gm = self.cfg.adob, self.cfg.nominal.inertia, self.cfg.smc.g_m
        if self._a_slow is None:
            self._a_slow = 1.0 - math.exp(-2.0 * math.pi * g.slow_cutoff_hz * dt)
            self._a_dob = math.exp(-gm * dt)
        # the regressor as the DOB sees the inertia: T^ = LPF_gm(G_r K_t~ I - M^ q_dot'), and
        # LPF_gm(q_dot') = gm (q_dot - LPF_gm(q_dot)), the low-pass held over a period as the DOB's is
        if self._rate_lp is None:
            self._rate_lp = crank_rate
        else:
            self._rate_lp = self._a_dob * self._rate_lp + (1.0 - self._a_dob) * self._rate_prev
        self._rate_prev = crank_rate
        phi = gm * (crank_rate - self._rate_lp)
        self._t_slow += self._a_slow * (t_hat - self._t_slow)
        self._phi_slow += self._a_slow * (phi - self._phi_slow)
        r, phi_f = t_hat - self._t_slow, phi - self._phi_slow          # the same high-pass on both
        m = self.inertia + dt * (g.gamma * r * phi_f - g.sigma * (self.inertia - m0))
        self.inertia = min(max(m, g.min_ratio * m0), g.max_ratio * m0)
        self.dob.inertia = self.inertia
