"""Controller-side device drivers for protocol v1: the motor drive, the encoder and the PSD camera.

`RigLink` owns the bus and the codec and routes each received frame to its
driver; the drivers keep the latest valid value and its age, so the loop can
detect a silent sensor. Nothing here raises on a bad frame: the codec counts it.
Another device map (a user's DBC, a CiA 402 drive) replaces this module, not the controller.
"""
from __future__ import annotations

import math

import can

from controller.linkage import Linkage
from drivers.bus import ReceiveErrors
from drivers.protocol import (Codec, EncoderFrame, EncoderStatus, ProtocolConfig, PsdFrame, PsdStatus,
                              Rejection, RigStatusFrame)


class _Sampled:
    def __init__(self) -> None:
        self.t_last: float | None = None   # monotonic time of the last valid frame [s]
        self.frames = 0

    def age(self, now: float) -> float:
        """Seconds since the last valid frame (inf before the first)."""
        return math.inf if self.t_last is None else now - self.t_last

    def on_frame(self, f, now: float) -> None:
        self.last, self.t_last = f, now
        self.frames += 1

    @staticmethod
    def frames_between(prev, f) -> int:
        """Frame periods from `prev` to `f`, from their rolling counters (at least 1)."""
        return (f.counter - prev.counter) & 0xFF or 1


class Encoder(_Sampled):
    """The crank encoder. `frame_period` [s] is the rig's ENCODER period (the counter advances one per
    frame); with `max_speed` [m/s] each frame is checked against what the trolley can do in that time."""

    def __init__(self, counts_per_rev: int = 16384, gear_ratio: float = 50.0, linkage: Linkage = Linkage(),
                 frame_period: float = 0.001, max_speed: float = math.inf):
        super().__init__()
        self.rad_per_count = 2 * math.pi / (counts_per_rev * gear_ratio)
        self.linkage = linkage
        self.frame_period, self.max_speed = frame_period, max_speed
        # quantisation slack: two counts, at the largest J of the linkage (J <= 2 l1)
        self._slack = 2 * self.rad_per_count * 2 * linkage.l1
        self.last: EncoderFrame | None = None
        self._x_last: float | None = None          # trolley_position of `last` [m]
        self.implausible: str | None = None      # the first implausible jump seen, for the supervisor

    def on_frame(self, f: EncoderFrame, now: float) -> None:
        prev, x0 = self.last, self._x_last
        super().on_frame(f, now)
        self._x_last = x = self.linkage.position(self.crank_angle)     # eq. (12), once per frame
        if prev is None or self.implausible is not None or math.isinf(self.max_speed):
            return
        frames = self.frames_between(prev, f)
        dx = abs(x - x0)
        if dx > self.max_speed * frames * self.frame_period + self._slack:
            self.implausible = (f"ENCODER jump of {dx * 1e3:.1f} mm in {frames} frame(s) "
                                f"({dx / (frames * self.frame_period):.2f} m/s, beyond safety.max_trolley_speed = "
                                f"{self.max_speed:g} m/s): a spoofed or corrupted sample, or a trolley out of control")

    @property
    def counts(self) -> int:
        return self.last.position_counts

    @property
    def crank_angle(self) -> float:
        return self.last.position_counts * self.rad_per_count

    @property
    def trolley_position(self) -> float:
        """[m], of the latest frame (eq. 12, computed when it arrived)."""
        return self._x_last


class PsdCamera(_Sampled):
    """The PSD camera. `frame_period` [s]: its frame period; `max_rate` [rad/s]: the fastest sway rate
    the pendulum can have; a larger step between two frames is flagged in `implausible`."""

    def __init__(self, frame_period: float = 0.001, max_rate: float = math.inf) -> None:
        super().__init__()
        self.frame_period, self.max_rate = frame_period, max_rate
        self.last: PsdFrame | None = None
        self.implausible: str | None = None

    def on_frame(self, f: PsdFrame, now: float) -> None:
        prev = self.last
        super().on_frame(f, now)
        if prev is None or self.implausible is not None or math.isinf(self.max_rate):
            return
        frames = self.frames_between(prev, f)
        step = abs(f.sway_angle - prev.sway_angle)
        if step > self.max_rate * frames * self.frame_period + 1e-5:
            self.implausible = (f"PSD_ANGLE jump of {math.degrees(step):.3f} deg in {frames} frame(s) "
                                f"(beyond safety.max_sway_rate_deg_s = {math.degrees(self.max_rate):g}): "
                                "a spoofed or corrupted sample, or a load out of control")

    @property
    def sway_angle(self) -> float:
        return self.last.sway_angle

    @property
    def valid(self) -> bool:
        return self.last is not None and bool(self.last.status & PsdStatus.VALID)


class MotorDrive(_Sampled):
    """Sends DRIVE_CMD; its state comes back in ENCODER status bits and RIG_STATUS."""

    def __init__(self, link: "RigLink"):
        super().__init__()
        self.link = link
        self.status: RigStatusFrame | None = None
        self.encoder_status = 0

    def command(self, current: float, flags: int, cycle: int) -> int:
        """Send one DRIVE_CMD; returns its rolling counter (echoed back in ENCODER byte 5)."""
        can_id, data = self.link.codec.encode_drive_cmd(current, flags, cycle)
        self.link.send(can_id, data)
        return data[6]

    def on_status(self, f: RigStatusFrame, now: float) -> None:
        self.status, self.t_last = f, now
        self.frames += 1

    @property
    def enabled(self) -> bool:
        return bool(self.encoder_status & EncoderStatus.DRIVE_ENABLED)

    @property
    def fault(self) -> bool:
        return bool(self.encoder_status & EncoderStatus.FAULT)


class RigLink:
    def __init__(self, bus: can.BusABC, protocol: ProtocolConfig = ProtocolConfig(), encoder: Encoder | None = None,
                 psd: PsdCamera | None = None):
        self.bus = bus
        self.protocol = protocol
        self.codec = Codec(protocol, role="controller")
        self.encoder = encoder or Encoder()
        self.psd = psd or PsdCamera()
        self.drive = MotorDrive(self)
        self.send_errors = 0
        self._rx = ReceiveErrors(bus)
        self.foreign_drive_cmds = 0             # DRIVE_CMD frames on the bus this node did not send
        self.rejections: list[Rejection] = []   # the most recent few, for messages

    def send(self, can_id: int, data: bytes) -> bool:
        try:
            self.bus.send(can.Message(arbitration_id=can_id, data=data, is_extended_id=False), timeout=0.0)
            return True
        except (can.CanError, OSError, ValueError):
            self.send_errors += 1
            return False

    def recv(self, timeout: float) -> can.Message | None:
        """One frame or None, never raising (drivers/bus.py ReceiveErrors): the supervisor's silence
        checks see a bus that keeps failing."""
        return self._rx.recv(timeout)

    @property
    def recv_errors(self) -> int:
        return self._rx.count

    @property
    def last_recv_error(self) -> str | None:
        return self._rx.last

    def handle(self, msg: can.Message, now: float):
        if msg.arbitration_id == self.protocol.drive_cmd_id and not msg.is_extended_id:
            self.foreign_drive_cmds += 1        # own frames never come back (TappedBus drops echoes)
        f = self.codec.decode(msg.arbitration_id, msg.data, msg.is_extended_id, msg.is_remote_frame)
        if isinstance(f, EncoderFrame):
            self.encoder.on_frame(f, now)
            self.drive.encoder_status = f.status
        elif isinstance(f, PsdFrame):
            self.psd.on_frame(f, now)
        elif isinstance(f, RigStatusFrame):
            self.drive.on_status(f, now)
        elif isinstance(f, Rejection):
            self.rejections = (self.rejections + [f])[-8:]
        return f

    def poll(self, now: float, timeout: float = 0.0, max_frames: int = 1000) -> int:
        """Drain what has arrived (waiting up to `timeout` for the first frame); returns frames handled."""
        n = 0
        while n < max_frames:
            msg = self.recv(timeout if n == 0 else 0.0)
            if msg is None:
                break
            self.handle(msg, now)
            n += 1
        return n
