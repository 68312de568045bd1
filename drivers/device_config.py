"""Typed configuration of the device backends: `[device]` in the TOML (drivers/device.py).

`drive` and `sway_sensor` name a backend in drivers.device.BACKENDS; each backend with settings
of its own has a sub-table here ([device.cia402], [device.dbc]).
"""
from __future__ import annotations

from dataclasses import dataclass

from controller.errors import require
from drivers.device import BACKENDS


@dataclass(frozen=True)
class DeviceConfig:
    drive: str = "protocol_v1"         # the backend that commands the drive and reads the crank angle
    sway_sensor: str = "protocol_v1"   # the backend that reads the sway angle

    def __post_init__(self) -> None:
        for name in ("drive", "sway_sensor"):
            v = getattr(self, name)
            require(v in BACKENDS, f"device.{name}", v, f"unknown device backend (known: {', '.join(sorted(BACKENDS))})")
