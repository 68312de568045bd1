"""Sensor models of the rig: the motor encoder and the PSD camera. Pure: explicit state, `reset()`.

The outputs are in the protocol's integer units (encoder counts, micro-radians),
so an offline run and a run over the bus see bit-identical measurements.
"""
from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from controller.errors import require
from drivers.device import rad_per_count


@dataclass(frozen=True)
class EncoderConfig:
    counts_per_rev: int = 16384   # per motor revolution
    gear_ratio: float = 50.0      # motor turns per crank turn
    rate_hz: float = 1000.0       # ENCODER frame rate in real-time mode

    def __post_init__(self) -> None:
        require(isinstance(self.counts_per_rev, int) and self.counts_per_rev > 0, "counts_per_rev",
                self.counts_per_rev, "must be a positive integer")
        require(self.gear_ratio > 0, "gear_ratio", self.gear_ratio, "must be > 0")
        require(0 < self.rate_hz <= 10000, "encoder rate_hz", self.rate_hz, "must be in (0, 10000] Hz")

    @property
    def rad_per_count(self) -> float:
        """Crank angle per encoder count [rad] (drivers/device.py: the one conversion)."""
        return rad_per_count(self.counts_per_rev, self.gear_ratio)


def encoder_counts(cfg: EncoderConfig, crank_angle: float) -> int:
    """Absolute motor-shaft position in counts; 0 counts is crank angle 0 (eq. 12)."""
    return math.floor(crank_angle / cfg.rad_per_count + 0.5)


@dataclass(frozen=True)
class PsdConfig:
    rate_hz: float = 1000.0         # camera frame rate
    latency_s: float = 0.0          # capture-to-frame delay
    noise_std: float = 0.0          # white noise on the angle [rad]
    resolution: float = 1.0e-6      # quantisation step [rad]; a multiple of 1 urad (the protocol's unit)
    range_rad: float = 0.35         # beyond +-range the camera reports OUT_OF_RANGE
    seed: int = 2

    def __post_init__(self) -> None:
        require(0 < self.rate_hz <= 10000, "psd rate_hz", self.rate_hz, "must be in (0, 10000] Hz")
        require(0 <= self.latency_s < 1.0, "psd latency_s", self.latency_s, "must be in [0, 1) s")
        require(self.noise_std >= 0, "psd noise_std", self.noise_std, "must be >= 0 rad")
        require(self.resolution >= 1e-6, "psd resolution", self.resolution, "must be >= 1e-6 rad (1 urad)")
        require(0 < self.range_rad < 2.0, "psd range_rad", self.range_rad, "must be in (0, 2) rad")


@dataclass(frozen=True)
class PsdSample:
    angle_urad: int   # sway angle [urad]
    valid: bool
    out_of_range: bool
    capture_time: float  # [s] simulation time the light spot was captured


class PsdCamera:
    """PSD camera: samples at its own rate, delivers each sample `latency_s` later."""

    def __init__(self, cfg: PsdConfig):
        self.cfg = cfg
        self.reset()

    def reset(self) -> None:
        # numpy's generator: one standard normal per capture, so a batch of scenarios
        # (hil/offline/batch.py) draws exactly the same noise from the same seed
        self._rng = np.random.default_rng(self.cfg.seed)
        self._frame = 0                 # index of the next capture
        self._pending: deque[PsdSample] = deque()
        self.latest: PsdSample | None = None

    def prime(self, sway_angle: float) -> None:
        """Before t = 0 the camera has been watching the load at rest: with a latency, the frame the
        controller sees first is one of that (else there would be none until t = latency)."""
        cfg = self.cfg
        out = abs(sway_angle) > cfg.range_rad
        urad = round(math.floor(sway_angle / cfg.resolution + 0.5) * cfg.resolution * 1e6)
        self.latest = PsdSample(0 if out else urad, not out, out, -cfg.latency_s)

    def update(self, t: float, sway_angle: float) -> PsdSample | None:
        """Call with the true angle at time t; returns a sample that became available now, else None."""
        cfg = self.cfg
        period = 1.0 / cfg.rate_hz
        while self._frame * period <= t + 1e-9:   # a capture is due
            a = sway_angle + (float(self._rng.standard_normal()) * cfg.noise_std if cfg.noise_std > 0 else 0.0)
            out = abs(a) > cfg.range_rad
            steps = math.floor(a / cfg.resolution + 0.5)
            urad = round(steps * cfg.resolution * 1e6)
            self._pending.append(PsdSample(0 if out else urad, not out, out, self._frame * period))
            self._frame += 1
        new = None
        while self._pending and self._pending[0].capture_time + cfg.latency_s <= t + 1e-9:
            new = self._pending.popleft()
        if new is not None:
            self.latest = new
        return new
