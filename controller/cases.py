"""The control cases by number: the one place a case is defined (its controller, its title, the paper's
published Table II row). Adding a case: its controller module, plus one `Case(...)` line below.

The paper's five (Section IV):
  1 sliding mode (eqs. 23-28)          2 the same with twice the switching gain
  3 PD + Lyapunov anti-sway (Ishino)   4 sliding mode + DOB (eqs. 31-32)
  5 filtered sliding mode + DOB (eq. 33)
Beyond it: 6 super-twisting (second-order) sliding mode + DOB (controller/super_twisting.py),
7 case 5 with the DOB's inertia adapted on line (controller/adaptive_dob.py).
"""
from __future__ import annotations

from dataclasses import dataclass
from types import MappingProxyType
from typing import Callable

from controller.adaptive_dob import AdaptiveDobSMC
from controller.base import ControllerBase
from controller.config import ControllerConfig
from controller.errors import ConfigError
from controller.pd_lyapunov import PdLyapunovAntiSway
from controller.smc import AntiSwaySMC
from controller.super_twisting import SuperTwistingSMC


@dataclass(frozen=True)
class Case:
    number: int
    title: str
    build: Callable[[ControllerConfig], ControllerBase]
    paper_table_ii: tuple[float, float, float] | None = None   # overshoot [m], SSE [m], sway p-p [deg]


def _pd(cfg: ControllerConfig) -> ControllerBase:
    c = PdLyapunovAntiSway(cfg)
    c.name = "case3"
    return c


_ALL = (
    Case(1, "sliding mode", lambda cfg: AntiSwaySMC(cfg, name="case1"), (0.7, 0.2, 1.7)),
    Case(2, "sliding mode, switching gain x2", lambda cfg: AntiSwaySMC(cfg, eta_scale=2.0, name="case2"),
         (-0.376, -0.005, 0.65)),
    Case(3, "PD + Lyapunov anti-sway", _pd, (-0.022, -0.01, 0.5)),
    Case(4, "sliding mode + DOB", lambda cfg: AntiSwaySMC(cfg, dob=True, name="case4"), (-0.019, -0.001, 0.001)),
    Case(5, "filtered sliding mode + DOB", lambda cfg: AntiSwaySMC(cfg, dob=True, lpf=True, name="case5"),
         (-0.02, 0.001, 0.002)),
    Case(6, "super-twisting SMC + DOB", lambda cfg: SuperTwistingSMC(cfg)),
    Case(7, "filtered SMC + adaptive DOB", lambda cfg: AdaptiveDobSMC(cfg)),
)
CASES: MappingProxyType[int, Case] = MappingProxyType({c.number: c for c in _ALL})   # read-only
PAPER_CASES = tuple(c.number for c in _ALL if c.paper_table_ii is not None)           # the paper's five


def make_controller(case: int, cfg: ControllerConfig | None = None) -> ControllerBase:
    try:
        spec = CASES[case]
    except (KeyError, TypeError):
        raise ConfigError(f"case = {case!r}: unknown control case, choose one of {sorted(CASES)}") from None
    return spec.build(cfg or ControllerConfig())


def case_title(case: int) -> str:
    """The case's title, or a plain label for a number this version does not know (an old recording)."""
    spec = CASES.get(case)
    return spec.title if spec else f"case {case} (not in this version)"
