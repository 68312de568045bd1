"""Typed configuration of the device backends: `[device]` in the TOML (drivers/device.py).

`drive` and `sway_sensor` name a backend in drivers.device.BACKENDS; a backend with settings of
its own has a sub-table here ([device.cia402], [device.dbc]); [device.sync] is the CANopen SYNC
the controller produces every control period. The virtual rig emulates what this table names.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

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
    """A CiA 402 servo drive on CANopen (drivers/cia402/device.py), commanded in torque.
    docs/deployment.md goes through each setting against a real drive's manual."""
    node_id: int = 1
    eds: str = ""                      # the drive's EDS file; "" = the emulated drive's (drivers/cia402/crane_drive.eds)
    mode: str = "auto"                 # "cst" (cyclic synchronous torque), "profile_torque", or "auto" (cst if supported)
    rated_current: float = 30.0        # [A]: the drive's motor rated current (0x6075, checked at start-up)
    torque_constant: float = 0.0412    # K_t [N m/A] at the motor shaft: target torque (0x6071) is per mille of the
                                       # motor rated torque 0x6076, read at start-up and checked against K_t * 0x6075
    torque_constant_tolerance: float = 0.05   # relative mismatch of K_t and 0x6076 / 0x6075 refused at start-up
    current_sign: int = 1              # +1: a positive current_cmd is a positive target torque
    counts_per_crank_rev: int = 819200  # position actual value (0x6064) increments per crank revolution
    position_sign: int = 1             # +1: position actual grows with the crank angle q
    position_offset: int = 0           # position actual value at crank angle q = 0
    heartbeat_ms: int = 50             # the drive's producer heartbeat time, written at start-up (0x1017)
    heartbeat_timeout_ms: float = 250.0  # no heartbeat for this long stops the run
    sdo_timeout_s: float = 3.0         # per SDO transfer at start-up (a slow host or emulating VM needs seconds)
    # The drive-side watchdog: the controller produces a heartbeat from its control loop; the drive
    # consumes it (0x1016) and reacts as 0x6007 says when it stops (the controller process died).
    master_node_id: int = 127          # the controller's heartbeat COB-ID is 0x700 + this
    master_heartbeat_ms: int = 65      # the controller's heartbeat period
    consumer_heartbeat_ms: int = 125   # the drive's consumer heartbeat time (0x1016 sub 1): < 2 periods, so the
                                       # drive stops within two periods of the controller's death; 60 ms more
                                       # than a period, so a loop a busy host holds up (this kernel's fair server:
                                       # up to 50 ms a second) does not stop a healthy run (50/90 did, in CI)
    abort_connection_option: int = 3   # 0x6007 where the drive has it: 1 fault, 2 disable voltage, 3 quick stop
    drive_has_own_watchdog: bool = False  # true only if the drive is known to stop by itself without the
                                          # controller (no 0x1016): the run then enables without one
    quick_stop_option_code: int = 2    # 0x605A, written at start-up: 1/2 slow-down/quick-stop ramp then switch
                                       # on disabled, 5/6 the same ramp and stay in quick stop active
    stop_timeout_s: float = 1.0        # the stop waits this long at most for the ramp to end, then disables
    dcf: str = ""                      # a DCF (an EDS with ParameterValue entries) downloaded at start-up
    startup_sdo: list = field(default_factory=list)   # [[index, subindex, value], ...] written (and read back)
                                                      # at start-up, after the DCF, e.g. [[0x60C2, 1, 1]]

    def __post_init__(self) -> None:
        p = "device.cia402"
        for name in ("node_id", "master_node_id"):
            v = getattr(self, name)
            require(isinstance(v, int) and 1 <= v <= 127, f"{p}.{name}", v, "must be a CANopen node id 1..127")
        require(self.master_node_id != self.node_id, f"{p}.master_node_id", self.master_node_id,
                f"must differ from node_id = {self.node_id} (two nodes with one heartbeat COB-ID)")
        require(self.mode in ("cst", "profile_torque", "auto"), f"{p}.mode", self.mode,
                "must be cst, profile_torque or auto")
        _finite_positive(self, p, "rated_current", "torque_constant", "heartbeat_timeout_ms", "sdo_timeout_s",
                         "stop_timeout_s", "torque_constant_tolerance")
        for name in ("current_sign", "position_sign"):
            require(getattr(self, name) in (1, -1), f"{p}.{name}", getattr(self, name), "must be 1 or -1")
        require(isinstance(self.counts_per_crank_rev, int) and self.counts_per_crank_rev > 0,
                f"{p}.counts_per_crank_rev", self.counts_per_crank_rev, "must be a positive integer")
        require(isinstance(self.position_offset, int) and -2**31 <= self.position_offset < 2**31,
                f"{p}.position_offset", self.position_offset, "must be an int32")
        for name in ("heartbeat_ms", "master_heartbeat_ms", "consumer_heartbeat_ms"):
            v = getattr(self, name)
            require(isinstance(v, int) and 1 <= v <= 65535, f"{p}.{name}", v, "must be 1..65535 ms")
        for name, top in (("heartbeat_timeout_ms", 10000.0), ("sdo_timeout_s", 60.0), ("stop_timeout_s", 60.0)):
            require(getattr(self, name) <= top, f"{p}.{name}", getattr(self, name),
                    f"must be <= {top:g}: longer disables the check it bounds")
        require(self.heartbeat_timeout_ms > self.heartbeat_ms, f"{p}.heartbeat_timeout_ms", self.heartbeat_timeout_ms,
                f"must be longer than heartbeat_ms = {self.heartbeat_ms} (every heartbeat would be late)")
        require(self.consumer_heartbeat_ms > self.master_heartbeat_ms, f"{p}.consumer_heartbeat_ms",
                self.consumer_heartbeat_ms, f"must be longer than master_heartbeat_ms = {self.master_heartbeat_ms} "
                "(the drive would stop on every heartbeat)")
        require(self.abort_connection_option in (1, 2, 3), f"{p}.abort_connection_option",
                self.abort_connection_option, "must be 1 (fault), 2 (disable voltage) or 3 (quick stop): "
                "0 (no action) would leave the drive running without its master")
        require(self.quick_stop_option_code in (1, 2, 5, 6), f"{p}.quick_stop_option_code",
                self.quick_stop_option_code, "must be 1, 2 (ramp, then switch on disabled), 5 or 6 (ramp, then stay "
                "in quick stop active): 0 coasts, 3/4/7/8 brake at the current or voltage limit")
        require(self.torque_constant_tolerance < 1, f"{p}.torque_constant_tolerance", self.torque_constant_tolerance,
                "must be a relative tolerance < 1")
        require(isinstance(self.startup_sdo, list), f"{p}.startup_sdo", self.startup_sdo,
                "must be a list of [index, subindex, value]")
        for i, w in enumerate(self.startup_sdo):
            ok = isinstance(w, list) and len(w) == 3 and all(isinstance(x, int) and not isinstance(x, bool) for x in w)
            require(ok and 0x1000 <= w[0] <= 0xFFFF and 0 <= w[1] <= 0xFF, f"{p}.startup_sdo[{i}]", w,
                    "must be [index 0x1000..0xFFFF, subindex 0..255, integer value]")

    @property
    def node_name(self) -> str:
        return f"CiA 402 drive node {self.node_id}"

    @property
    def rated_torque(self) -> float:
        """The rated torque [N m] the configuration implies (K_t * rated current): what 0x6076 must show."""
        return self.torque_constant * self.rated_current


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
    sampling: str = "auto"             # "sync": it samples on each SYNC (silent = a SYNC unanswered); "own_clock":
                                       # on its own clock (silent = no frame for the timeout; sample time = arrival);
                                       # "auto": "sync" if the DBC's GenMsgSendType names SYNC, else "own_clock"

    def __post_init__(self) -> None:
        p = "device.dbc"
        require(self.unit in ("deg", "rad", "mrad", "urad"), f"{p}.unit", self.unit, "must be deg, rad, mrad or urad")
        require(self.sampling in ("auto", "sync", "own_clock"), f"{p}.sampling", self.sampling,
                "must be auto, sync or own_clock")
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
