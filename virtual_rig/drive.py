"""The emulated servo drive: enable / quick stop / fault reset, watchdog, current and travel limits. Pure.

State machine (CiA 402 in spirit, reduced to protocol v1's four states):

| from      | event                                        | to        | note                         |
|-----------|----------------------------------------------|-----------|------------------------------|
| BOOT      | start-up done                                | DISABLED  |                              |
| DISABLED  | DRIVE_CMD with ENABLE, without QUICK_STOP    | ENABLED   | only if the previous valid DRIVE_CMD had no ENABLE (an enable edge, as CiA 402's shutdown -> enable): a drive that restarted mid-run is not re-enabled by a stream of ENABLEs |
| ENABLED   | DRIVE_CMD without ENABLE                     | DISABLED  | current to zero              |
| ENABLED   | DRIVE_CMD with QUICK_STOP                    | DISABLED  | current to zero at once      |
| ENABLED   | no valid DRIVE_CMD for watchdog_ms           | FAULT     | WATCHDOG, latched            |
| ENABLED   | trolley at an end stop                       | FAULT     | TRAVEL_END_STOP, latched     |
| ENABLED   | DRIVE_CMD counter repeated / out of sequence | FAULT     | COUNTER_CONFLICT (a second sender), latched; a stop in it is honoured first |
| any       | injected fault                               | FAULT     | INJECTED, latched            |
| FAULT     | DRIVE_CMD with FAULT_RESET                   | DISABLED  | only way out of FAULT        |

Only ENABLED applies current.
"""
from __future__ import annotations

from dataclasses import dataclass

from controller.errors import require
from drivers.protocol import DriveFlags, EncoderStatus, FaultCode, RigState


@dataclass(frozen=True)
class DriveConfig:
    current_limit: float = 30.0       # drive's own limit [A] (int16 mA on the bus)
    watchdog_ms: float = 20.0         # real-time mode only
    travel_limit_margin: float = 0.005  # current into a limit is blocked within this distance [m]

    def __post_init__(self) -> None:
        require(0 < self.current_limit <= 32.767, "drive current_limit", self.current_limit, "must be in (0, 32.767] A")
        require(self.watchdog_ms > 0, "watchdog_ms", self.watchdog_ms, "must be > 0 ms")
        require(self.travel_limit_margin >= 0, "travel_limit_margin", self.travel_limit_margin, "must be >= 0 m")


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
        self.echo = 0
        self.ever_enabled = False
        self.armed = False           # the last valid DRIVE_CMD had no ENABLE: the next ENABLE may enable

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

    def check_watchdog(self, now: float) -> None:
        if self.state == RigState.ENABLED and self.last_cmd_time is not None \
                and (now - self.last_cmd_time) * 1000.0 > self.cfg.watchdog_ms:
            self.fault(FaultCode.WATCHDOG)

    def output(self, trolley_position: float, at_stop: bool) -> float:
        """Current to apply now [A]: zero unless ENABLED, clamped, blocked into a travel limit."""
        if self.state == RigState.ENABLED and at_stop:
            self.fault(FaultCode.TRAVEL_END_STOP)
        i = self.current_cmd if self.state == RigState.ENABLED else 0.0
        lim = self.cfg.current_limit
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
