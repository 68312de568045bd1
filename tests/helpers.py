"""A minimal controller-side client over the real drivers, for the cross-process tests."""
from __future__ import annotations

import time

from drivers.devices import RigLink
from drivers.protocol import DriveFlags, EncoderFrame


def wait_for(pred, timeout: float, link: RigLink, step: float = 0.01) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        link.poll(time.monotonic(), timeout=step)
        if pred():
            return True
    return False


def lockstep_exchange(link: RigLink, current: float, flags: int, cycle: int, timeout: float = 10.0) -> EncoderFrame:
    """Send one DRIVE_CMD and wait for the ENCODER frame that echoes it."""
    counter = link.drive.command(current, flags, cycle)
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
