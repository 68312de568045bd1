"""Case 6: super-twisting (second-order) sliding mode on the paper's surface s_x (eq. 23), with the DOB.

The paper's Section V names higher-order sliding mode as the cure for chattering under strong
disturbances. Levant's super-twisting algorithm replaces eq. (27)'s discontinuous term:

    b~ u_x = x_cmd'' - k1 |s|^(1/2) sgn(s) + v - k_x s,     v' = -k2 sgn(s)

The control is continuous (sgn only enters through an integral), so the current does not switch at
the control rate as cases 1, 2 and 4 do, and it needs no low-pass (case 5's eq. 33) that delays it.
Convergence to s = s' = 0 in finite time holds for a perturbation of s's dynamics whose derivative
is bounded by L, with k1 = 1.5 sqrt(L), k2 = 1.1 L a classical choice (Levant 1993, Int. J. Control
58(6); Moreno & Osorio 2012, IEEE TAC 57(4), strict Lyapunov function). The DOB (eq. 32) takes the
bulk of the disturbance, so L is the residual's rate and the gains stay small. While the current is
saturated the integral v is held when its update would push further into the limit (conditional
integration), so it does not wind up behind a disturbance the drive cannot overcome. Gains:
`[controller.sta]`.
"""
from __future__ import annotations

import math

from controller.base import ControlOutput, Measurement
from controller.config import ControllerConfig
from controller.smc import AntiSwaySMC
from controller.trajectory import Reference


class SuperTwistingSMC(AntiSwaySMC):
    def __init__(self, cfg: ControllerConfig, name: str = "case6"):
        super().__init__(cfg, dob=True, name=name)

    def reset(self) -> None:
        super().reset()
        self.v = 0.0            # the super-twisting integral term [m/s^2]

    def _law(self, m: Measurement, ref: Reference, dt: float) -> ControlOutput:
        g, st = self.cfg.smc, self.cfg.sta
        jac, x, xd, qd, th, e, eth, s = self._surface(m, ref, dt)            # (23)
        sgn = math.copysign(1.0, s) if s else 0.0
        acc = ref.acceleration - st.k1 * math.sqrt(abs(s)) * sgn + self.v - g.k_x * s
        t_hat = self.dob.update(self.last_current, qd, dt)                        # (32)
        i, sat = self.current_for(acc, jac, t_hat)                                # (16)-(22)
        # v' = -k2 sgn(s), conditionally integrated (anti-windup): held while the current is at its
        # limit and the integration would push it further there (the current rises with acc)
        if not (sat and -sgn * i > 0.0):
            self.v -= st.k2 * sgn * dt
        return ControlOutput(i, x, xd, th, e, eth, s, acc, t_hat, sat)
