"""Recording a run: the raw bus traffic as a candump `.log` (python-can's Logger/LogReader/`can.player`
read it), written off the control cycle.

`TappedBus` wraps the bus the drivers use and hands every frame sent or received to a
`BoundedWorker`; the cycle never touches the disk.
"""
from __future__ import annotations

import time
from pathlib import Path

import can

from hil.offcycle import BoundedWorker


class BusLog:
    """Writes frames to a candump .log file from its own thread."""

    def __init__(self, path: Path, channel: str = "can0"):
        self.path = Path(path)
        self._writer = can.CanutilsLogWriter(str(self.path), channel=channel)
        self.worker = BoundedWorker("bus-log", self._writer.on_message_received, maxsize=200_000)

    def offer(self, msg: can.Message) -> None:
        self.worker.offer(msg)

    def close(self) -> dict:
        drained = self.worker.close()
        self._writer.stop()
        st = self.worker.stats()
        st["frames_written"] = st.pop("handled")
        st["complete"] = drained and st["dropped"] == 0 and st["errors"] == 0
        return st


class TappedBus:
    """The bus as the drivers see it, with every frame also offered to `log` (send and receive)."""

    def __init__(self, bus: can.BusABC, log: BusLog | None):
        self._bus = bus
        self._log = log

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self._bus.send(msg, timeout)
        if self._log is not None:
            msg.timestamp = time.time()
            msg.is_rx = False
            self._log.offer(msg)

    def recv(self, timeout: float | None = None) -> can.Message | None:
        msg = self._bus.recv(timeout)
        if msg is not None and self._log is not None:
            self._log.offer(msg)
        return msg

    def shutdown(self) -> None:
        self._bus.shutdown()
