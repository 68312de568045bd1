"""Case 3: PD position control with a Lyapunov (energy) based anti-sway term.

    v_as    = k_theta (sin theta - sin theta_cmd)          anti-sway trolley velocity
    x_ref'' = x_cmd'' - k_p e_x - k_d (e_x' - v_as)

The load's energy E = 1/2 m l^2 th'^2 + m g l (1 - cos th) obeys, by eq. (2),
dE/dt = -m l cos(th) th' x''. A trolley acceleration k_theta cos(th) th' would give
dE/dt = -m l k_theta cos^2(th) th'^2 <= 0, but added directly to a stiff PD it is
turned by the PD loop and pumps energy in. So the PD tracks the trolley velocity
v_as instead, whose derivative is that energy-removing acceleration; at rest the
position loop is the usual PD (docs/controllers.md: reasoning, linearised eigenvalues).
"""
from __future__ import annotations

import math

from controller.base import ControllerBase, ControlOutput, Measurement
from controller.trajectory import Reference


class PdLyapunovAntiSway(ControllerBase):
    name = "pd_lyapunov"

    def _law(self, m: Measurement, ref: Reference, dt: float) -> ControlOutput:
        g = self.cfg.pd
        q, jac, x, xd, qd, th = self._estimate(m, dt)
        e = x - ref.position
        ed = xd - ref.velocity
        eth = th - ref.sway
        v_as = g.k_theta * (math.sin(th) - math.sin(ref.sway))  # anti-sway trolley velocity
        acc = ref.acceleration - g.k_p * e - g.k_d * (ed - v_as)
        i, sat = self.current_for(acc, jac, 0.0)
        return ControlOutput(i, x, xd, th, e, eth, 0.0, acc, 0.0, sat)
