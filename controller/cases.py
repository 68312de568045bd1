"""The paper's five control cases (Section IV) by number."""
from __future__ import annotations

from controller.base import ControllerBase
from controller.config import ControllerConfig
from controller.errors import ConfigError
from controller.pd_lyapunov import PdLyapunovAntiSway
from controller.smc import AntiSwaySMC

CASES = {
    1: "sliding mode",
    2: "sliding mode, switching gain x2",
    3: "PD + Lyapunov anti-sway",
    4: "sliding mode + DOB",
    5: "filtered sliding mode + DOB",
}


def make_controller(case: int, cfg: ControllerConfig | None = None) -> ControllerBase:
    cfg = cfg or ControllerConfig()
    if case == 1:
        return AntiSwaySMC(cfg, name="case1")
    if case == 2:
        return AntiSwaySMC(cfg, eta_scale=2.0, name="case2")
    if case == 3:
        c = PdLyapunovAntiSway(cfg)
        c.name = "case3"
        return c
    if case == 4:
        return AntiSwaySMC(cfg, dob=True, name="case4")
    if case == 5:
        return AntiSwaySMC(cfg, dob=True, lpf=True, name="case5")
    raise ConfigError(f"case = {case!r}: unknown control case, choose one of {sorted(CASES)}")
