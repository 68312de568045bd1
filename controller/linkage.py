"""Crank-slider linkage that turns the crank angle into trolley position (paper eqs. 12-16).

    x = fw(q) = sqrt(l2^2 - l1^2 cos^2 q) + l1 sin q                    (12)
    J(q) = dx/dq = l1 cos q + l1^2 sin q cos q / sqrt(l2^2 - l1^2 cos^2 q)

The paper's eq. (13) is misprinted (it divides the l1 cos q term by the root
too); J above is the true derivative of (12). q in rad, x in m, J in m/rad.
q in (-pi/2, pi/2) maps monotonically onto x in (l2 - l1, l2 + l1).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

from controller.errors import require


@dataclass(frozen=True)
class Linkage:
    l1: float = 0.77  # crank (link 1) length [m], Table I
    l2: float = 0.8   # connecting rod (link 2) length [m], Table I

    def __post_init__(self) -> None:
        require(self.l1 > 0, "l1", self.l1, "must be > 0 m")
        require(self.l2 > self.l1, "l2", self.l2, f"must be > l1 = {self.l1} m (else the linkage locks)")

    def position(self, q: float) -> float:
        """Trolley position x [m] at crank angle q [rad], eq. (12)."""
        c = math.cos(q)
        return math.sqrt(self.l2 * self.l2 - self.l1 * self.l1 * c * c) + self.l1 * math.sin(q)

    def jacobian(self, q: float) -> float:
        """dx/dq [m/rad], the corrected eq. (13)."""
        c, s = math.cos(q), math.sin(q)
        return self.l1 * c + self.l1 * self.l1 * s * c / math.sqrt(self.l2 * self.l2 - self.l1 * self.l1 * c * c)

    def position_and_jacobian(self, q: float) -> tuple[float, float]:
        """(x, J) at q in one pass: the control cycle needs both."""
        c, s = math.cos(q), math.sin(q)
        r = math.sqrt(self.l2 * self.l2 - self.l1 * self.l1 * c * c)
        return r + self.l1 * s, self.l1 * c + self.l1 * self.l1 * s * c / r

    def jacobian_dot_coeff(self, q: float) -> float:
        """dJ/dq [m/rad^2], so that x'' = J q'' + (dJ/dq) q'^2 (eq. 16 without the approximation)."""
        l1, l2 = self.l1, self.l2
        c, s = math.cos(q), math.sin(q)
        r2 = l2 * l2 - l1 * l1 * c * c
        r = math.sqrt(r2)
        # d/dq [l1^2 s c / r] = l1^2 [(c^2 - s^2) r - s c * (l1^2 c s / r)] / r^2
        return -l1 * s + l1 * l1 * ((c * c - s * s) / r - l1 * l1 * s * s * c * c / (r2 * r))

    @property
    def x_min(self) -> float:
        return self.l2 - self.l1

    @property
    def x_max(self) -> float:
        return self.l2 + self.l1

    def crank_angle(self, x: float) -> float:
        """Inverse of eq. (12) on (-pi/2, pi/2), by bisection (monotonic there; not for the hot path)."""
        require(self.x_min < x < self.x_max, "trolley_position", x,
                f"outside the linkage's reachable range ({self.x_min:.3f}, {self.x_max:.3f}) m")
        lo, hi = -math.pi / 2, math.pi / 2
        for _ in range(200):
            mid = 0.5 * (lo + hi)
            if self.position(mid) < x:
                lo = mid
            else:
                hi = mid
        return 0.5 * (lo + hi)
