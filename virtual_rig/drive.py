"""The emulated servo drive: enable / quick stop / fault reset, watchdog, current and travel limits. Pure.

State machine (CiA 402 in spirit, reduced to protocol v1's four states):

| from      | event                                        | to        | note                         |
|-----------|----------------------------------------------|-----------|------------------------------|
| BOOT      | start-up done                                | DISABLED  |                              |
| DISABLED  | DRIVE_CMD with ENABLE, without QUICK_STOP    | ENABLED   | on an edge only (note 1)     |
| ENABLED   | DRIVE_CMD without ENABLE                     | DISABLED  | current to zero              |
| ENABLED   | DRIVE_CMD with QUICK_STOP                    | DISABLED  | current to zero at once      |
| ENABLED   | no valid DRIVE_CMD for watchdog_ms           | FAULT     | WATCHDOG, latched            |
| ENABLED   | trolley at an end stop                       | FAULT     | TRAVEL_END_STOP, latched     |
| ENABLED   | DRIVE_CMD counter repeated / out of sequence | FAULT     | COUNTER_CONFLICT, latched (2)|
| any       | injected fault                               | FAULT     | INJECTED, latched            |
| FAULT     | DRIVE_CMD with FAULT_RESET                   | DISABLED  | only way out of FAULT        |

1. Only if the previous valid DRIVE_CMD had no ENABLE (an enable edge, as CiA 402's shutdown ->
   enable operation): a drive that restarted mid-run is not re-enabled by a stream of ENABLEs.
2. A second sender on DRIVE_CMD; a stop command in such a frame is honoured first.

Only ENABLED applies the commanded current. Leaving ENABLED by any path (disable, QUICK_STOP,
any fault) starts the **quick-stop ramp**: the drive applies i = -quick_stop_gain * q_dot (clamped
at the current limit) to bring the crank to rest, then engages the **holding brake** when the
crank rate falls below `brake_rate` or after `quick_stop_time_s`, whichever is first (a real servo
drive's quick-stop/fault reaction, then its brake output). The brake is released on the next ENABLE.
A drive that starts up is braked.

The emulated CiA 402 drive (virtual_rig/cia402_node.py) drives this power stage through
`enable_torque`, `ramp_stop` and `power_off` instead: its stop is the reaction its object
dictionary configures (a deceleration ramp tracked by a PI speed loop, or coasting), not the
protocol v1 ramp-and-brake above.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

from controller.errors import require
from drivers.protocol_v1.codec import DriveFlags, EncoderStatus, FaultCode, RigState


@dataclass(frozen=True)
class EmulatedCia402Config:
    """[drive.cia402]: how the emulated CiA 402 drive behaves where real drives differ, so a
    controller configuration can be tried against the drive a lab has before it is powered."""
    holding_brake: bool = False         # disable voltage engages a brake; without one the axis coasts
    fixed_mapping: bool = False         # RPDO1/TPDO1 mappings read-only (0x1600/0x1A00 abort 0x06010002)
    fixed_tpdo_torque: bool = False     # with fixed_mapping: TPDO1 carries torque actual 0x6077, not current 0x6078
    modes: str = "cst+pt"               # supported drive modes (0x6502): "cst+pt", "cst", "pt"
    rated_torque_mNm: int = 0           # motor rated torque 0x6076 [mN m]; 0: K_t * rated current, as it should be
    requires_interpolation_period: bool = False   # cyclic synchronous torque faults (EMCY 0x6320) at enable
                                                  # unless 0x60C2 was written
    rpdo_timeout_ms: float = 0.0        # > 0: also fault when no RPDO came for this long (some drives have one);
                                        # 0: only the consumer heartbeat (0x1016) watches the master

    def __post_init__(self) -> None:
        require(self.modes in ("cst+pt", "cst", "pt"), "drive.cia402.modes", self.modes, "must be cst+pt, cst or pt")
        require(isinstance(self.rated_torque_mNm, int) and 0 <= self.rated_torque_mNm < 2**32,
                "drive.cia402.rated_torque_mNm", self.rated_torque_mNm, "must be 0 (K_t * rated current) or a uint32")
        require(math.isfinite(self.rpdo_timeout_ms) and self.rpdo_timeout_ms >= 0, "drive.cia402.rpdo_timeout_ms",
                self.rpdo_timeout_ms, "must be >= 0 ms (0: off)")
        require(not self.fixed_tpdo_torque or self.fixed_mapping, "drive.cia402.fixed_tpdo_torque",
                self.fixed_tpdo_torque, "needs fixed_mapping = true")


@dataclass(frozen=True)
class DriveConfig:
    current_limit: float = 30.0       # drive's own limit [A] (int16 mA on the bus)
    watchdog_ms: float = 20.0         # real-time mode only
    travel_limit_margin: float = 0.005  # current into a limit is blocked within this distance [m]
    # Quick-stop ramp: ~50 ms time constant on the rig's ~5 kg m^2 crank-axis inertia at 2.06 N m/A.
    quick_stop_gain: float = 50.0     # [A per rad/s of crank rate]
    quick_stop_time_s: float = 0.3    # the brake engages at the latest this long after leaving ENABLED
    brake_rate: float = 0.02          # [rad/s] crank rate below which the brake engages
    # CiA 402 deceleration ramps (virtual_rig/cia402_node.py): the drive's speed loop tracks the ramp
    ramp_speed_gain: float = 200.0    # [A per rad/s of crank rate error]
    ramp_speed_ti: float = 0.02       # [s] integral time of that loop
    cia402: EmulatedCia402Config = EmulatedCia402Config()

    def __post_init__(self) -> None:
        for name in ("current_limit", "watchdog_ms", "travel_limit_margin", "quick_stop_gain", "quick_stop_time_s",
                     "brake_rate", "ramp_speed_gain", "ramp_speed_ti"):
            v = getattr(self, name)
            require(isinstance(v, (int, float)) and math.isfinite(v), f"drive.{name}", v, "must be a finite number")
        require(self.quick_stop_gain >= 0, "drive.quick_stop_gain", self.quick_stop_gain, "must be >= 0 A s/rad")
        require(0 < self.quick_stop_time_s <= 5.0, "drive.quick_stop_time_s", self.quick_stop_time_s,
                "must be in (0, 5] s")
        require(self.brake_rate > 0, "drive.brake_rate", self.brake_rate, "must be > 0 rad/s")
        require(self.ramp_speed_gain > 0 and self.ramp_speed_ti > 0, "drive.ramp_speed_gain/ramp_speed_ti",
                (self.ramp_speed_gain, self.ramp_speed_ti), "must be > 0")
        require(0 < self.current_limit <= 32.767, "drive current_limit", self.current_limit, "must be in (0, 32.767] A")
        require(0 < self.watchdog_ms <= 10_000, "watchdog_ms", self.watchdog_ms,
                "must be in (0, 10000] ms (a watchdog that never trips is no watchdog)")
        require(0 <= self.travel_limit_margin < 1.0, "travel_limit_margin", self.travel_limit_margin,
                "must be in [0, 1) m")


class DriveModel:
    def __init__(self, cfg: DriveConfig, travel_min: float, travel_max: float):
        self.cfg = cfg
        self.travel_min, self.travel_max = travel_min, travel_max
        self.reset()

    def reset(self) -> None:
        self.state = RigState.DISABLED
        self.fault_code = FaultCode.NONE
        self.watchdog_tripped = False
        self.current_cmd = 0.0       # last valid command [A]
        self.current = 0.0           # what the motor gets [A]
        self.current_limited = False
        self.travel_limit = False
        self.last_cmd_time: float | None = None
        self.watchdog_gap_ms: float | None = None   # when the watchdog tripped: ms since the last command
        self.echo = 0
        self.ever_enabled = False
        self.armed = False           # the last valid DRIVE_CMD had no ENABLE: the next ENABLE may enable
        self.brake = True            # holding brake engaged (at start-up, and after each quick-stop ramp)
        self.ramp_time: float | None = None   # [s] into the quick-stop ramp, None when not ramping
        self.watchdog_on = True      # the CiA 402 drive watches its master through the consumer heartbeat instead
        self.reaction: str | None = None     # CiA 402 only: "ramp" (tracking a deceleration), "coast"; None: v1
        self.ramp_decel = 0.0        # [rad/s^2] of the crank
        self.ramp_v0: float | None = None   # crank rate when the ramp began [rad/s]
        self.ramp_integral = 0.0
        self.ramp_done = False       # the ramp reached zero speed (or its time bound)

    def on_command(self, current: float, flags: int, counter: int, now: float) -> None:
        """A valid DRIVE_CMD arrived at time `now` [s]."""
        self.last_cmd_time = now
        self.echo = counter
        if self.state == RigState.FAULT:
            if flags & DriveFlags.FAULT_RESET:
                self.state, self.fault_code, self.watchdog_tripped = RigState.DISABLED, FaultCode.NONE, False
                self.armed = not flags & DriveFlags.ENABLE
            self.current_cmd = 0.0
            return
        if flags & DriveFlags.QUICK_STOP or not flags & DriveFlags.ENABLE:
            self.state = RigState.DISABLED
            self.current_cmd = 0.0
            self.armed = not flags & DriveFlags.ENABLE
            return
        if self.state == RigState.DISABLED:
            if not self.armed:
                self.current_cmd = 0.0
                return
            self.state = RigState.ENABLED
            self.ever_enabled = True
        self.armed = False
        self.current_cmd = current

    def fault(self, code: FaultCode) -> None:
        self.state, self.fault_code = RigState.FAULT, code
        self.current_cmd = 0.0
        if code == FaultCode.WATCHDOG:
            self.watchdog_tripped = True

    # -- the CiA 402 drive's power stage ---------------------------------------------
    def enable_torque(self, current: float, now: float) -> None:
        """Follow `current` [A] (OPERATION ENABLED)."""
        self.state, self.reaction, self.ever_enabled, self.armed = RigState.ENABLED, None, True, False
        self.current_cmd, self.last_cmd_time = current, now

    def ramp_stop(self, decel: float) -> None:
        """Decelerate the crank at `decel` [rad/s^2] to rest, then hold it there (speed loop at zero)."""
        if self.state == RigState.ENABLED:
            self.state = RigState.DISABLED
        if self.reaction != "ramp":
            self.reaction, self.ramp_v0, self.ramp_integral, self.ramp_time, self.ramp_done = "ramp", None, 0.0, 0.0, False
        self.ramp_decel = decel
        self.current_cmd = 0.0

    def power_off(self, brake: bool) -> None:
        """Power stage off: the axis coasts, or the holding brake engages where the drive has one."""
        if self.state == RigState.ENABLED:
            self.state = RigState.DISABLED
        self.reaction, self.current_cmd, self.ramp_time = (None if brake else "coast"), 0.0, None
        self.brake = brake

    def _ramp_current(self, crank_rate: float, dt: float) -> float:
        if self.ramp_v0 is None:
            self.ramp_v0, self.ramp_time = crank_rate, 0.0
        v0, a = self.ramp_v0, self.ramp_decel
        left = max(0.0, abs(v0) - a * self.ramp_time)
        v_ref = math.copysign(left, v0)
        err = v_ref - crank_rate
        self.ramp_integral += err * dt
        if left == 0.0 and (abs(crank_rate) < self.cfg.brake_rate
                            or self.ramp_time > abs(v0) / a + self.cfg.quick_stop_time_s):
            self.ramp_done = True
        self.ramp_time += dt
        return self.cfg.ramp_speed_gain * (err + self.ramp_integral / self.cfg.ramp_speed_ti)

    def check_watchdog(self, now: float) -> None:
        if self.watchdog_on and self.state == RigState.ENABLED and self.last_cmd_time is not None \
                and (now - self.last_cmd_time) * 1000.0 > self.cfg.watchdog_ms:
            self.watchdog_gap_ms = round((now - self.last_cmd_time) * 1000.0, 2)   # how long none came
            self.fault(FaultCode.WATCHDOG)

    def output(self, trolley_position: float, at_stop: bool, crank_rate: float = 0.0, dt: float = 0.0) -> float:
        """Current to apply now [A] for the next `dt` s: the command while ENABLED (clamped, blocked
        into a travel limit), the quick-stop ramp after leaving ENABLED, zero once braked."""
        if self.state == RigState.ENABLED and at_stop:
            self.fault(FaultCode.TRAVEL_END_STOP)
        lim = self.cfg.current_limit
        if self.state == RigState.ENABLED:
            self.brake, self.ramp_time = False, None
            i = self.current_cmd
        elif self.reaction == "coast":
            i = 0.0
        elif self.reaction == "ramp":
            self.brake = False
            i = self._ramp_current(crank_rate, dt)
        elif self.brake:
            i = 0.0
        else:
            if self.ramp_time is None:
                self.ramp_time = 0.0
            if abs(crank_rate) < self.cfg.brake_rate or self.ramp_time >= self.cfg.quick_stop_time_s:
                self.brake, self.ramp_time = True, None
                i = 0.0
            else:
                i = -self.cfg.quick_stop_gain * crank_rate
                self.ramp_time += dt
        self.current_limited = abs(i) > lim
        i = max(-lim, min(lim, i))
        m = self.cfg.travel_limit_margin
        self.travel_limit = (trolley_position >= self.travel_max - m and i > 0) or \
                            (trolley_position <= self.travel_min + m and i < 0)
        if self.travel_limit:
            i = 0.0
        self.current = i
        return i

    @property
    def encoder_status(self) -> int:
        s = 0
        if self.state == RigState.ENABLED:
            s |= EncoderStatus.DRIVE_ENABLED
        if self.state == RigState.FAULT:
            s |= EncoderStatus.FAULT
        if self.watchdog_tripped:
            s |= EncoderStatus.WATCHDOG_TRIPPED
        if self.current_limited:
            s |= EncoderStatus.CURRENT_LIMITED
        if self.travel_limit:
            s |= EncoderStatus.TRAVEL_LIMIT
        return int(s)
