"""Case 3: PD position control with a Lyapunov (energy) based anti-sway term.

    x_ref'' = x_cmd'' - k_p e_x - k_d e_x' + k_theta cos(theta) e_theta'

The load's energy E = 1/2 m l^2 th'^2 + m g l (1 - cos th) obeys, by eq. (2),
dE/dt = -m l cos(th) th' x''. With the anti-sway part of x'' equal to
k_theta cos(th) th', that part contributes dE/dt = -m l k_theta cos^2(th) th'^2 <= 0:
it only ever removes swing energy. The PD part is the usual stable trolley
loop; k_theta is kept well below the PD bandwidth so the two time scales do
not fight (docs/controllers.md gives the linearised eigenvalues).
"""
from __future__ import annotations

import math

from controller.base import ControllerBase, ControlOutput, Measurement
from controller.trajectory import Reference


class PdLyapunovAntiSway(ControllerBase):
    name = "pd_lyapunov"

    def _law(self, m: Measurement, ref: Reference, dt: float) -> ControlOutput:
        g = self.cfg.pd
        q, jac, x, xd, qd, th, thd = self._estimate(m, dt)
        e = x - ref.position
        ed = xd - ref.velocity
        eth = th - ref.sway
        v_as = g.k_theta * (math.sin(th) - math.sin(ref.sway))  # anti-sway trolley velocity
        acc = ref.acceleration - g.k_p * e - g.k_d * (ed - v_as)
        i, sat = self.current_for(acc, jac, 0.0)
        return ControlOutput(i, x, xd, th, thd, e, eth, 0.0, acc, 0.0, sat)
