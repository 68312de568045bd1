"""Case 7: case 5 (filtered sliding mode + DOB) with the DOB's nominal inertia adapted on line.

The paper's Section V: "applying adaptive DOB to enhance the tracking error performance". The DOB
(eq. 32) lumps everything the nominal model misses into T^, including the inertia error: with a
true crank inertia M and a nominal M^, T^ ~ T_slow + (M - M^) theta_ref''. The slow part (drag,
friction) is what a DOB should carry; the acceleration-proportional part it can only follow with
its lag 1/g_m, which is the tracking error in the LSPB's ramps. So the part of T^ above
`slow_cutoff_hz` is attributed to inertia and M^ follows it by a gradient law with leakage and
projection:

    r = T^ - LPF_slow(T^),    M^' = gamma r theta_ref'' - sigma (M^ - M~),    M^ in [min, max] x M~

and both eq. (22)'s feed-forward and the DOB's own model use M^. With r = (M - M^) theta_ref'' + w
the law is the standard gradient estimator of a linearly parameterised error; V = (M - M^)^2 / (2 gamma)
gives V' = -(M - M^)^2 theta_ref''^2 + ... <= 0 up to the residual w and the leakage, so M^ stays
bounded (projection, sigma-modification) and converges while the trajectory accelerates
(persistent excitation in the ramps); at rest theta_ref'' = 0 and only the leakage acts
(Ioannou & Sun, Robust Adaptive Control, 1996, ch. 8.5; Slotine & Li, Applied Nonlinear Control,
1991, ch. 8). Gains: `[controller.adob]`.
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
        self._t_slow = 0.0          # LPF_slow(T^) [N m]
        self._a_slow = None

    def _adapt(self, crank_accel_ref: float, t_hat: float, dt: float) -> None:
        g, m0 = self.cfg.adob, self.cfg.nominal.inertia
        if self._a_slow is None:
            self._a_slow = 1.0 - math.exp(-2.0 * math.pi * g.slow_cutoff_hz * dt)
        self._t_slow += self._a_slow * (t_hat - self._t_slow)
        r = t_hat - self._t_slow
        m = self.inertia + dt * (g.gamma * r * crank_accel_ref - g.sigma * (self.inertia - m0))
        self.inertia = min(max(m, g.min_ratio * m0), g.max_ratio * m0)
        self.dob.inertia = self.inertia
