"""Typed configuration of the device backends: `[device]` in the TOML (drivers/device.py).

`drive` and `sway_sensor` name a backend in drivers.device.BACKENDS; a backend with settings of
its own has a sub-table here ([device.cia402], [device.dbc]); [device.sync] is the CANopen SYNC
the controller produces every control period. The virtual rig emulates what this table names.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

from controller.errors import require
from drivers.device import BACKENDS


def _finite_positive(obj, prefix: str, *names: str) -> None:
    for n in names:
        v = getattr(obj, n)
        require(isinstance(v, (int, float)) and math.isfinite(v) and v > 0, f"{prefix}.{n}", v,
                "must be a finite number > 0")


@dataclass(frozen=True)
class SyncConfig:
    """CANopen SYNC (CiA 301): sent by the controller right after each cycle's drive command; drives
    apply the command and sensors sample on it, so the sample age is one period by design."""
    enabled: bool = False
    cob_id: int = 0x080

    def __post_init__(self) -> None:
        require(isinstance(self.cob_id, int) and 0 < self.cob_id <= 0x7FF, "device.sync.cob_id", self.cob_id,
                "must be an 11-bit identifier (1..0x7FF)")


@dataclass(frozen=True)
class Cia402Config:
    """A CiA 402 servo drive on CANopen (drivers/cia402/device.py), commanded in torque."""
    node_id: int = 1
    eds: str = ""                      # the drive's EDS file; "" = the emulated drive's (drivers/cia402/crane_drive.eds)
    mode: str = "auto"                 # "cst" (cyclic synchronous torque), "profile_torque", or "auto" (cst if supported)
    rated_current: float = 30.0        # [A]: the drive's motor rated current (0x6075, checked at start-up);
                                       # target torque and current actual are per mille of it
    current_sign: int = 1              # +1: a positive current_cmd is a positive target torque
    counts_per_crank_rev: int = 819200  # position actual value (0x6064) increments per crank revolution
    position_sign: int = 1             # +1: position actual grows with the crank angle q
    position_offset: int = 0           # position actual value at crank angle q = 0
    heartbeat_ms: int = 50             # the drive's producer heartbeat time, written at start-up (0x1017)
    heartbeat_timeout_ms: float = 250.0  # no heartbeat for this long stops the run
    sdo_timeout_s: float = 1.0         # per SDO transfer at start-up

    def __post_init__(self) -> None:
        p = "device.cia402"
        require(isinstance(self.node_id, int) and 1 <= self.node_id <= 127, f"{p}.node_id", self.node_id,
                "must be a CANopen node id 1..127")
        require(self.mode in ("cst", "profile_torque", "auto"), f"{p}.mode", self.mode,
                "must be cst, profile_torque or auto")
        _finite_positive(self, p, "rated_current", "heartbeat_timeout_ms", "sdo_timeout_s")
        for name in ("current_sign", "position_sign"):
            require(getattr(self, name) in (1, -1), f"{p}.{name}", getattr(self, name), "must be 1 or -1")
        require(isinstance(self.counts_per_crank_rev, int) and self.counts_per_crank_rev > 0,
                f"{p}.counts_per_crank_rev", self.counts_per_crank_rev, "must be a positive integer")
        require(isinstance(self.position_offset, int) and -2**31 <= self.position_offset < 2**31,
                f"{p}.position_offset", self.position_offset, "must be an int32")
        require(isinstance(self.heartbeat_ms, int) and 1 <= self.heartbeat_ms <= 65535, f"{p}.heartbeat_ms",
                self.heartbeat_ms, "must be 1..65535 ms")
        require(self.heartbeat_timeout_ms > self.heartbeat_ms, f"{p}.heartbeat_timeout_ms", self.heartbeat_timeout_ms,
                f"must be longer than heartbeat_ms = {self.heartbeat_ms} (every heartbeat would be late)")

    @property
    def node_name(self) -> str:
        return f"CiA 402 drive node {self.node_id}"


@dataclass(frozen=True)
class DbcSensorConfig:
    """The sway angle from a user's DBC (drivers/dbc_sensor.py): value = sign * (decoded - offset) in
    `unit`, with the DBC's own factor and offset applied by the decode."""
    file: str = ""                     # the DBC file (relative paths: to the TOML file's folder)
    message: str = ""                  # message name in the DBC
    angle_signal: str = ""             # the sway angle signal
    unit: str = "deg"                  # "deg", "rad", "mrad" or "urad": the signal's physical unit
    sign: int = 1                      # -1 if the sensor counts the angle the other way (paper: theta > 0 ...)
    offset: float = 0.0                # the signal's value at sway_angle = 0, in `unit`
    valid_signal: str = ""             # optional: a signal that is non-zero when the value is valid
    valid_value: int = 1               # ... and the raw value that means valid
    counter_signal: str = ""           # optional rolling counter, checked like protocol v1's
    crc_signal: str = ""               # optional CRC-8/SAE-J1850 over the id and the other bytes (protocol v1's rule)
    rate_hz: float = 1000.0            # the sensor's frame rate (silence and plausibility checks)

    def __post_init__(self) -> None:
        p = "device.dbc"
        require(self.unit in ("deg", "rad", "mrad", "urad"), f"{p}.unit", self.unit, "must be deg, rad, mrad or urad")
        require(self.sign in (1, -1), f"{p}.sign", self.sign, "must be 1 or -1")
        require(math.isfinite(self.offset), f"{p}.offset", self.offset, "must be finite")
        _finite_positive(self, p, "rate_hz")
        require(not self.crc_signal or self.counter_signal, f"{p}.crc_signal", self.crc_signal,
                "needs counter_signal too (the CRC protects a counted frame)")


@dataclass(frozen=True)
class DeviceConfig:
    drive: str = "protocol_v1"         # the backend that commands the drive and reads the crank angle
    sway_sensor: str = "protocol_v1"   # the backend that reads the sway angle
    sync: SyncConfig = SyncConfig()
    cia402: Cia402Config = Cia402Config()
    dbc: DbcSensorConfig = DbcSensorConfig()

    def __post_init__(self) -> None:
        for name in ("drive", "sway_sensor"):
            v = getattr(self, name)
            require(v in BACKENDS, f"device.{name}", v, f"unknown device backend (known: {', '.join(sorted(BACKENDS))})")
            require(name in BACKENDS[v][2], f"device.{name}", v,
                    f"this backend cannot serve as {name} (it serves: {', '.join(BACKENDS[v][2])})")
        if self.sway_sensor == "dbc":
            for name in ("file", "message", "angle_signal"):
                require(getattr(self.dbc, name), f"device.dbc.{name}", "", "must be set when sway_sensor = \"dbc\"")
        require(self.drive != "cia402" or self.sync.enabled, "device.sync.enabled", self.sync.enabled,
                "must be true with drive = \"cia402\": its PDOs are synchronous (they answer SYNC)")
