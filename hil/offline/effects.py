"""What the bus and the host do to a real-time loop, for the offline simulators (`[loop_effects]`).

Off by default: an offline run is the lockstep run. With it, each control period may
  * see a stale sample (probability `stale_probability`): the controller gets the previous
    period's encoder and camera values, as after a lost frame or a sample one period old
    (the phase drift between the rig's and the controller's clocks, docs/performance.md);
  * be late (probability `late_probability`): the new current reaches the drive only after
    `late_fraction` of the period, the previous one still driving the plant until then.
The draws come from numpy's generator seeded with `seed`, two per period in a fixed order, so the
scalar simulator and the batch simulator (and a replay of a sweep's scenario) draw the same.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from controller.errors import require


@dataclass(frozen=True)
class LoopEffectsConfig:
    stale_probability: float = 0.0   # per period
    late_probability: float = 0.0    # per period
    late_fraction: float = 0.5       # of the period the new command arrives late
    seed: int = 3

    def __post_init__(self) -> None:
        for name in ("stale_probability", "late_probability"):
            v = getattr(self, name)
            require(isinstance(v, (int, float)) and 0.0 <= v <= 1.0, f"loop_effects.{name}", v, "must be in [0, 1]")
        require(isinstance(self.late_fraction, (int, float)) and 0.0 < self.late_fraction < 1.0,
                "loop_effects.late_fraction", self.late_fraction, "must be in (0, 1)")

    @property
    def active(self) -> bool:
        return self.stale_probability > 0 or self.late_probability > 0


def draws(cfg: LoopEffectsConfig, n_periods: int) -> tuple[np.ndarray, np.ndarray]:
    """(stale, late) booleans per period."""
    u = np.random.default_rng(cfg.seed).random((n_periods, 2))
    return u[:, 0] < cfg.stale_probability, u[:, 1] < cfg.late_probability


def split(cfg: LoopEffectsConfig, dt: float) -> tuple[float, float]:
    """The two parts of a period the plant is stepped over when effects are active [s]."""
    a = cfg.late_fraction * dt
    return a, dt - a
