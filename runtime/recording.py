"""Recording a run: the raw bus traffic in any format python-can's can.Logger writes (candump `.log` by
default; `.asc`, `.blf`, `.mf4`, `.trc`, `.csv` by the file's extension), which can.LogReader and
`can.player` read back, written off the control cycle.

`TappedBus` wraps the bus the drivers use and hands every frame sent or received to a
`BoundedWorker`; the cycle never touches the disk.
"""
from __future__ import annotations

import csv
import threading
import time
from pathlib import Path

import can

from runtime.offcycle import BoundedWorker


class BusLog:
    """Writes frames from its own thread. The candump default is flushed after every batch (every few
    ms), so a kill -9 leaves whole lines that can.LogReader reads to the end; text formats (.asc,
    .trc, .csv) are flushed the same way; binary ones (.blf, .mf4) keep python-can's own buffering
    and are complete once the run ends (docs/architecture.md)."""

    def __init__(self, path: Path, channel: str = "can0"):
        self.path = Path(path)
        if self.path.suffix.lower() == ".log":
            self._writer = can.CanutilsLogWriter(str(self.path), channel=channel)
        else:
            self._writer = can.Logger(str(self.path))
        self._file = getattr(self._writer, "file", None)
        self._flush = self.path.suffix.lower() in (".log", ".asc", ".trc", ".csv", ".txt")
        self.worker = BoundedWorker("bus-log", self._writer.on_message_received, maxsize=200_000,
                                    batch=self._write)

    def _write(self, msgs: list) -> None:
        for m in msgs:
            self._writer.on_message_received(m)
        if self._flush and self._file is not None:
            self._file.flush()

    def offer(self, msg: can.Message) -> None:
        self.worker.offer(msg)

    def close(self) -> dict:
        drained = self.worker.close()
        self._writer.stop()
        st = self.worker.stats()
        st["frames_written"] = st.pop("handled")
        st["file"] = self.path.name
        st["complete"] = drained and st["dropped"] == 0 and st["errors"] == 0
        return st


class TappedBus:
    """The bus as the drivers see it, with every frame also offered to `log`, once each.

    Sent frames are logged with the time taken just before `send()`; a frame the interface loops back
    to its sender (udp_multicast does) is recognised by its identifier and bytes, dropped, and never
    logged twice. Timestamps in the log never go backwards (a receive timestamp from the interface
    that is older than the last logged frame is raised to it), so `can.player` replays it in order.
    """

    def __init__(self, bus: can.BusABC, log: BusLog | None):
        self._bus = bus
        self._log = log
        self._sent: dict[tuple[int, bytes], int] = {}   # frames sent whose loop-back may still come
        self._t_last = 0.0
        self.own_echoes = 0

    def _stamp(self, t: float) -> float:
        if t < self._t_last:
            t = self._t_last
        self._t_last = t
        return t

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        msg.timestamp = self._stamp(time.time())
        msg.is_rx = False
        self._bus.send(msg, timeout)
        key = (msg.arbitration_id, bytes(msg.data))
        if len(self._sent) > 1024:            # an interface that does not loop back: forget old ones
            self._sent.clear()
        self._sent[key] = self._sent.get(key, 0) + 1
        if self._log is not None:
            self._log.offer(msg)

    def recv(self, timeout: float | None = None) -> can.Message | None:
        while True:
            msg = self._bus.recv(timeout)
            if msg is None:
                return None
            key = (msg.arbitration_id, bytes(msg.data))
            n = self._sent.get(key)
            if n:
                if n == 1:
                    del self._sent[key]
                else:
                    self._sent[key] = n - 1
                self.own_echoes += 1
                timeout = 0.0
                continue
            if self._log is not None:
                msg.timestamp = self._stamp(msg.timestamp or time.time())
                self._log.offer(msg)
            return msg

    def shutdown(self) -> None:
        self._bus.shutdown()

    @property
    def state(self):
        """The interface's bus state where it reports one (python-can BusState), else None."""
        try:
            return self._bus.state
        except (NotImplementedError, AttributeError, can.CanError):
            return None


class CsvStream:
    """timeseries.csv and timing.csv written while the run goes, from their own thread.

    Every `period` s the rows completed since the last write are appended and flushed (a kill -9
    loses at most that much). Timing rows trail by `timing_lag` cycles, because a cycle's
    command->answer latency is filled in when the answer arrives. A failed write sets
    `proc.recording_error`, which the safety supervisor turns into a safe stop.
    """

    def __init__(self, run_dir: Path, columns, timing_columns, period: float = 0.25, timing_lag: int = 50):
        """Opens both files and writes their headers (raises OSError where it cannot); `start(proc)`."""
        self.proc, self.period, self.lag = None, period, timing_lag
        self._files = []
        self._written = [0, 0]
        self.error: str | None = None
        for name, cols in (("timeseries.csv", columns), ("timing.csv", timing_columns)):
            f = open(Path(run_dir) / name, "w", newline="")
            csv.writer(f).writerow(cols)
            f.flush()
            self._files.append(f)
        self._done = threading.Event()
        self._thread = threading.Thread(target=self._run, name="csv", daemon=True)

    def start(self, proc, bus_log: "BusLog | None" = None) -> "CsvStream":
        """Stream `proc.rows` / `proc.timing` up to `proc.cycles` from now on; a failing `bus_log`
        writer is reported the same way as a failing CSV write."""
        self.proc, self._bus_log = proc, bus_log
        self._thread.start()
        return self

    def _write(self, final: bool) -> None:
        done = self.proc.cycles                       # rows 0..done-1 are complete
        for j, (f, arr) in enumerate(zip(self._files, (self.proc.rows, self.proc.timing))):
            end = done if final or j == 0 else max(0, done - self.lag)
            start = self._written[j]
            if end <= start:
                continue
            csv.writer(f).writerows(arr[start:end].tolist())
            f.flush()
            self._written[j] = end

    def _run(self) -> None:
        from runtime.realtime import background_thread
        background_thread()
        while not self._done.wait(self.period):
            try:
                self._write(final=False)
            except (OSError, ValueError) as exc:
                self._fail(exc)
                return
            w = self._bus_log.worker if self._bus_log is not None else None
            if w is not None and (w.errors or w.dropped) and self.proc.recording_error is None:
                self.proc.recording_error = (f"writing bus.log: {w.errors} write error(s), {w.dropped} frame(s) "
                                             f"dropped ({w.last_error or 'queue full'})")

    def _fail(self, exc: Exception) -> None:
        self.error = f"{type(exc).__name__}: {exc}"
        self.proc.recording_error = f"writing the CSVs: {self.error}"

    def close(self) -> dict:
        """Write what is left and close; returns {"rows": ..., "complete": ..., "error": ...}."""
        self._done.set()
        if self.proc is None:
            for f in self._files:
                f.close()
            return {"rows": 0, "timing_rows": 0, "complete": False, "error": "never started"}
        self._thread.join(10)
        if self.error is None:
            try:
                self._write(final=True)
            except (OSError, ValueError) as exc:
                self._fail(exc)
        for f in self._files:
            try:
                f.close()
            except OSError as exc:
                if self.error is None:
                    self._fail(exc)
        return {"rows": self._written[0], "timing_rows": self._written[1],
                "complete": self.error is None and self._written[0] == self.proc.cycles, "error": self.error}
