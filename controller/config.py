"""Typed configuration of the controller side: nominal model (Table I), gains, trajectory."""
from __future__ import annotations

import math
from dataclasses import dataclass

from controller.errors import require


def _positive(obj, *names: str) -> None:
    for n in names:
        v = getattr(obj, n)
        require(isinstance(v, (int, float)) and math.isfinite(v) and v > 0, n, v, "must be a finite number > 0")


def _non_negative(obj, *names: str) -> None:
    for n in names:
        v = getattr(obj, n)
        require(isinstance(v, (int, float)) and math.isfinite(v) and v >= 0, n, v, "must be a finite number >= 0")


@dataclass(frozen=True)
class NominalParams:
    """The controller's nominal model, Table I. See docs/controllers.md for the units of M and G_r K_t."""

    trolley_mass: float = 3.0         # m_x~ [kg]
    load_mass: float = 1.0            # m~ [kg]
    gravity: float = 9.807            # g [m/s^2]
    rope_length: float = 0.64         # l [m]
    trolley_damping: float = 2.5      # d_vx~ [kg/s]
    inertia: float = 0.5              # M~, nominal crank-axis inertia of eq. (22) [kg m^2]
    torque_constant: float = 10.3     # K_t~ [N m/A]
    torque_gear_ratio: float = 1 / 50  # G_r of eqs. (9), (22): crank torque per motor torque as the paper uses it
    l1: float = 0.77                  # [m]
    l2: float = 0.8                   # [m]

    def __post_init__(self) -> None:
        _positive(self, "trolley_mass", "load_mass", "gravity", "rope_length", "inertia", "torque_constant",
                  "torque_gear_ratio", "l1", "l2")
        _non_negative(self, "trolley_damping")
        require(self.l2 > self.l1, "l2", self.l2, f"must be > l1 = {self.l1} m")

    @property
    def torque_per_amp(self) -> float:
        """G_r K_t~ [N m/A], the nominal crank torque per ampere of eq. (22)."""
        return self.torque_gear_ratio * self.torque_constant


@dataclass(frozen=True)
class SmcGains:
    """Anti-sway sliding mode, eqs. (23)-(33); Table I defaults."""

    c_x: float = 3.0          # trolley feedback gain [1/s]
    c_theta: float = 3.54     # swing-angle feedback gain [m/(s rad)]
    k_i: float = 0.05         # integral gain [1/s^2]
    k_x: float = 5.45         # sliding-mode gain [1/s]
    eta_x: float = 5.45       # switching gain [m/s^2]
    delta: float = 0.0004     # smoothing of sgn, eq. (28) [m/s]
    g_m: float = 5.0          # DOB cut-off, eq. (32) [rad/s]
    k_f: float = 1500.0       # variable-bandwidth LPF gain, eq. (33) [rad/m]

    def __post_init__(self) -> None:
        _positive(self, "c_x", "k_x", "eta_x", "delta", "g_m", "k_f")
        _non_negative(self, "c_theta", "k_i")


@dataclass(frozen=True)
class PdGains:
    """Case 3: PD + Lyapunov (energy) based anti-sway; see docs/controllers.md."""

    k_p: float = 300.0      # [1/s^2]
    k_d: float = 60.0       # [1/s]
    k_theta: float = 2.0    # anti-sway trolley velocity per sin(sway) [m/s]

    def __post_init__(self) -> None:
        _positive(self, "k_p", "k_d")
        _non_negative(self, "k_theta")


@dataclass(frozen=True)
class SuperTwistingGains:
    """Case 6: super-twisting (second-order) sliding mode on the paper's surface; docs/controllers.md."""

    # L: the bound on the rate of what the DOB leaves in s's dynamics, s' = u + phi, |phi'| <= L;
    # measured on `paper` with exact sensors, |phi'| (10 Hz) has p95 15 and p99 35 m/s^3 (steps such as
    # the drag's onset or a breakaway have no bound; the DOB takes them within 1 / g_m)
    perturbation_rate: float = 28.0   # L [m/s^3]

    def __post_init__(self) -> None:
        _positive(self, "perturbation_rate")

    @property
    def k1(self) -> float:
        """sqrt-term gain [m^0.5/s^1.5] = 1.5 sqrt(L) (Levant 1993; Moreno & Osorio 2012)."""
        return 1.5 * math.sqrt(self.perturbation_rate)

    @property
    def k2(self) -> float:
        """integral-of-sign gain [m/s^3] = 1.1 L."""
        return 1.1 * self.perturbation_rate


@dataclass(frozen=True)
class AdaptiveDobGains:
    """Case 7: the DOB's nominal inertia adapted on line; docs/controllers.md."""

    gamma: float = 30.0              # adaptation gain [1/(N m s)]: M^' = gamma r phi (controller/adaptive_dob.py)
    sigma: float = 0.05              # leakage towards the nominal inertia [1/s] (sigma-modification)
    slow_cutoff_hz: float = 0.2      # what the DOB estimate keeps below this is the slow drag, not inertia [Hz]
    min_ratio: float = 0.4           # projection: M^ within [min_ratio, max_ratio] x M~
    max_ratio: float = 2.5

    def __post_init__(self) -> None:
        _positive(self, "gamma", "slow_cutoff_hz", "min_ratio", "max_ratio")
        _non_negative(self, "sigma")
        require(self.min_ratio < 1.0 < self.max_ratio, "adob.min_ratio/max_ratio", (self.min_ratio, self.max_ratio),
                "must bracket 1 (the nominal inertia)")


@dataclass(frozen=True)
class ControllerConfig:
    nominal: NominalParams = NominalParams()
    smc: SmcGains = SmcGains()
    pd: PdGains = PdGains()
    sta: SuperTwistingGains = SuperTwistingGains()
    adob: AdaptiveDobGains = AdaptiveDobGains()
    current_limit: float = 30.0           # saturation of the current command [A]

    def __post_init__(self) -> None:
        _positive(self, "current_limit")
        require(self.current_limit <= 32.767, "current_limit", self.current_limit,
                "must be <= 32.767 A (int16 mA in DRIVE_CMD)")


@dataclass(frozen=True)
class TrajectoryConfig:
    """LSPB travelling phase then the arrival phase (Table I)."""

    start_position: float = 0.3   # not given in the paper; keeps J(q) in 0.73-1.28 m/rad (docs/controllers.md)
    t0: float = 1.0               # initial time [s]
    t_ramp_up: float = 1.7        # t1 [s]
    t_cruise: float = 1.0         # t2 [s]
    t_ramp_down: float = 1.7      # t3 [s]
    v_max: float = 0.4            # [m/s]
    duration: float = 15.0        # travelling + arrival [s]
    sway_reference: bool = True   # Lee's model-following sway reference in the travelling phase

    def __post_init__(self) -> None:
        _positive(self, "t_ramp_up", "t_ramp_down", "v_max", "duration")
        _non_negative(self, "t0", "t_cruise")
        require(self.duration >= self.t_travel, "duration", self.duration,
                f"must cover the travelling phase (>= {self.t_travel:.3f} s)")

    @property
    def t_travel(self) -> float:
        """End of the travelling phase, t_tra [s]."""
        return self.t0 + self.t_ramp_up + self.t_cruise + self.t_ramp_down

    @property
    def distance(self) -> float:
        return self.v_max * (0.5 * self.t_ramp_up + self.t_cruise + 0.5 * self.t_ramp_down)

    @property
    def end_position(self) -> float:
        return self.start_position + self.distance
