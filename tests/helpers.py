"""A minimal frame-level protocol v1 client for the cross-process rig tests: it plays the
controller's side of the wire (DRIVE_CMD out, the rig's frames decoded) without the device layer,
so a test can send exactly the frames it wants."""
from __future__ import annotations

import time

import can

from drivers.protocol_v1.codec import (Codec, DriveFlags, EncoderFrame, EncoderStatus, ProtocolConfig, PsdFrame,
                                       RigStatusFrame)


class _Last:
    def __init__(self) -> None:
        self.last = None
        self.t_last: float | None = None
        self.frames = 0


class RawLink:
    def __init__(self, bus: can.BusABC, protocol: ProtocolConfig = ProtocolConfig()):
        self.bus = bus
        self.codec = Codec(protocol, role="controller")
        self.encoder, self.psd, self.status = _Last(), _Last(), None

    def command(self, current: float, flags: int, cycle: int) -> int:
        """Send one DRIVE_CMD; returns its rolling counter."""
        can_id, data = self.codec.encode_drive_cmd(current, flags, cycle)
        self.bus.send(can.Message(arbitration_id=can_id, data=data, is_extended_id=False))
        return data[6]

    def handle(self, msg: can.Message, now: float):
        f = self.codec.decode(msg.arbitration_id, msg.data, msg.is_extended_id, msg.is_remote_frame)
        dev = self.encoder if isinstance(f, EncoderFrame) else self.psd if isinstance(f, PsdFrame) else None
        if dev is not None:
            dev.last, dev.t_last = f, now
            dev.frames += 1
        elif isinstance(f, RigStatusFrame):
            self.status = f
        return f

    def poll(self, now: float, timeout: float = 0.0) -> int:
        n = 0
        while True:
            msg = self.bus.recv(timeout if n == 0 else 0.0)
            if msg is None:
                return n
            self.handle(msg, now)
            n += 1

    @property
    def enabled(self) -> bool:
        return self.encoder.last is not None and bool(self.encoder.last.status & EncoderStatus.DRIVE_ENABLED)

    @property
    def fault(self) -> bool:
        return self.encoder.last is not None and bool(self.encoder.last.status & EncoderStatus.FAULT)


def wait_for(pred, timeout: float, link: RawLink, step: float = 0.01) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        link.poll(time.monotonic(), timeout=step)
        if pred():
            return True
    return False


def lockstep_exchange(link: RawLink, current: float, flags: int, cycle: int, timeout: float = 10.0) -> EncoderFrame:
    """Send one DRIVE_CMD and wait for the ENCODER frame that echoes it."""
    counter = link.command(current, flags, cycle)
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        msg = link.bus.recv(0.5)
        if msg is None:
            continue
        f = link.handle(msg, time.monotonic())
        if isinstance(f, EncoderFrame) and f.echo == counter:
            return f
    raise TimeoutError(f"no ENCODER echo of DRIVE_CMD counter {counter}")


ENABLE = int(DriveFlags.ENABLE)
