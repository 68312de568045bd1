"""Recording a run: the raw bus traffic in any format python-can's can.Logger writes (candump `.log` by
default; `.asc`, `.blf`, `.mf4`, `.trc`, `.csv` by the file's extension), which can.LogReader and
`can.player` read back, written off the control cycle.

`TappedBus` wraps the bus the drivers use and hands every frame sent or received to `BusLog`;
the cycle never touches the disk, nor formats a line: writers run in processes of their own
(runtime/offprocess.py).
"""
from __future__ import annotations

import threading
import time
from pathlib import Path

import can
import numpy as np

from drivers.bus import interface_echoes
from runtime.offprocess import HEADER_BYTES, SharedChild
from runtime.recording_writer import (CYCLES, FRAME, FRAMES_STORED, FRAMES_WRITTEN, ROWS_WRITTEN, TIMING_WRITTEN,
                                      frame_flags)


def read_bus_log(path: Path):
    """The frames of a bus recording, each with its absolute timestamp [UNIX s], in any format BusLog
    writes. (can.LogReader gives ASC timestamps relative to the start unless told otherwise, and drops
    that option for `.asc.gz`.)"""
    name = Path(path).name.lower()
    if name.endswith(".asc.gz"):
        import gzip
        return can.ASCReader(gzip.open(path, "rt"), relative_timestamp=False)
    if name.endswith(".asc"):
        return can.ASCReader(str(path), relative_timestamp=False)
    return can.LogReader(str(path))


class BusLog:
    """bus.log, written by a process of its own (runtime/recording_writer.py) from a ring of frames in
    shared memory: `offer()` only packs the frame into its slot. The writer takes the frames every
    20 ms and flushes text formats (candump `.log`, `.asc`, `.trc`, `.csv`) each time, so a kill -9
    of the control process leaves whole lines, and the writer still writes every frame stored before
    it; binary ones (.blf, .mf4) keep python-can's own buffering and are complete once it ends.
    A full ring drops the frame and counts it (`dropped`), and the run stops on it."""

    def __init__(self, path: Path, channel: str = "can0", capacity: int = 1 << 17, wait: bool = True):
        """Starts the writer, which opens the file (raises OSError where it cannot; with `wait` false,
        `started()` does: so that several writers start at once)."""
        self.path = Path(path)
        self.capacity = capacity
        self._child = SharedChild("buslog", capacity * FRAME.size,
                                  {"path": str(self.path), "channel": channel, "capacity": capacity, "period": 0.02})
        self._mem, self._slots = self._child.mem, self._child.slots
        self.offered = 0
        self.dropped = 0
        self._stored = 0
        if wait:
            self.started()

    def started(self) -> "BusLog":
        self._child.started()
        return self

    def offer(self, msg: can.Message) -> bool:
        self.offered += 1
        i = self._stored
        if i - self._slots[FRAMES_WRITTEN] >= self.capacity:
            self.dropped += 1
            return False
        data = bytes(msg.data or b"")
        FRAME.pack_into(self._mem, HEADER_BYTES + FRAME.size * (i % self.capacity), msg.timestamp,
                        msg.arbitration_id, frame_flags(msg), msg.dlc, len(data), data)
        self._stored = i + 1
        self._slots[FRAMES_STORED] = i + 1       # after the frame: the writer takes it from here
        return True

    @property
    def errors(self) -> int:
        return self._child.errors()

    @property
    def last_error(self) -> str | None:
        return self._child.last_error()

    def writer_alive(self) -> bool:
        return self._child.alive()

    def close(self) -> dict:
        end = self._child.close()
        st = {"offered": self.offered, "dropped": self.dropped, "errors": self.errors,
              "last_error": self.last_error}
        if end is None:
            st["errors"] += 1
            st["last_error"] = st["last_error"] or f"the bus-log writer process ended early (exit {self._child.p.returncode})"
        st["frames_written"] = (end or {}).get("frames_written", 0)
        st["file"] = self.path.name
        st["complete"] = end is not None and st["dropped"] == 0 and st["errors"] == 0 \
            and st["frames_written"] == self._stored
        return st


class TappedBus:
    """The bus as the drivers see it, with every frame also offered to `log`, once each.

    Sent frames are logged with the time taken just before `send()`. On an interface that loops frames
    back to their sender (udp_multicast; `echoes`, detected by drivers.bus.interface_echoes) a
    received frame equal to one sent and not yet echoed is that echo: dropped, never logged twice,
    never seen by a backend as a second master. On any other interface every received frame is
    real, even if it is byte for byte one sent before (a replay), and is kept. Timestamps in the
    log never go backwards (a receive timestamp from the interface that is older than the last
    logged frame is raised to it), so `can.player` replays it in order.
    """

    def __init__(self, bus: can.BusABC, log: BusLog | None, echoes: bool | None = None):
        self._bus = bus
        self._log = log
        self.echoes = interface_echoes(bus) if echoes is None else echoes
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
        if self.echoes:
            key = (msg.arbitration_id, bytes(msg.data))
            if len(self._sent) > 1024:        # echoes lost on the way: forget old ones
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
            n = self._sent.get(key) if self.echoes else None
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

    def __getattr__(self, name: str):
        # what the interface itself reports (python-can's `state`, crane_local's `unseen_peers`, ...)
        if name.startswith("_"):
            raise AttributeError(name)
        return getattr(self._bus, name)

    @property
    def state(self):
        """The interface's bus state where it reports one (python-can BusState), else None."""
        try:
            return self._bus.state
        except (NotImplementedError, AttributeError, can.CanError):
            return None


class CsvStream:
    """timeseries.csv and timing.csv, written while the run goes by a process of its own
    (runtime/recording_writer.py) from the loop's own arrays, which `start()` moves into shared memory.

    Here, a thread only hands the writer the number of complete rows every `period` s and watches for
    failures; the loop does nothing but fill its rows. Timing rows trail by `timing_lag` cycles,
    because a cycle's command->answer latency is filled in when the answer arrives. A kill -9 of this
    process loses no completed row: the writer sees its stdin close and writes them all. A failed write
    sets `proc.recording_error`, which the safety supervisor turns into a safe stop.
    """

    def __init__(self, run_dir: Path, columns, timing_columns, n_rows: int, period: float = 0.1,
                 timing_lag: int = 50, wait: bool = True):
        """Starts the writer, which opens both files and writes their headers (raises OSError where it
        cannot; with `wait` false, `started()` does); `start(proc)` then streams `proc.rows` /
        `proc.timing` (`n_rows` rows each)."""
        self.proc, self.period, self.lag = None, period, timing_lag
        self.n_rows, self.widths = n_rows, (len(columns), len(timing_columns))
        self._size = n_rows * 8 * sum(self.widths)
        self._child = SharedChild("csv", self._size, {
            "run_dir": str(run_dir), "columns": list(columns), "timing_columns": list(timing_columns),
            "n_rows": n_rows, "timing_lag": timing_lag, "period": period})
        self.error: str | None = None
        self._done = threading.Event()
        self.budget = None                  # runtime.realtime.HelperBudget, once the thread runs
        self._thread = threading.Thread(target=self._run, name="csv", daemon=True)
        if wait:
            self.started()

    def started(self) -> "CsvStream":
        self._child.started()
        return self

    def start(self, proc, bus_log: "BusLog | None" = None) -> "CsvStream":
        """Stream `proc.rows` / `proc.timing` up to `proc.cycles` from now on (their values move into the
        shared memory; the arrays keep their shapes); a failing `bus_log` is reported the same way."""
        self.started()
        n, (w0, w1) = self.n_rows, self.widths
        if proc.rows.shape != (n, w0) or proc.timing.shape != (n, w1):
            raise ValueError(f"CsvStream for {n} rows of {w0} + {w1} columns, given {proc.rows.shape} + {proc.timing.shape}")
        buf = memoryview(self._child.mem)[HEADER_BYTES:HEADER_BYTES + self._size]
        rows = np.ndarray((n, w0), dtype=np.float64, buffer=buf[:n * w0 * 8])
        timing = np.ndarray((n, w1), dtype=np.float64, buffer=buf[n * w0 * 8:])
        rows[:], timing[:] = proc.rows, proc.timing
        proc.rows, proc.timing = rows, timing
        self.proc, self._bus_log = proc, bus_log
        self._thread.start()
        return self

    def _check(self) -> None:
        proc = self.proc
        self._child.slots[CYCLES] = proc.cycles
        if proc.recording_error is not None:
            return
        if self._child.errors():
            self.error = self._child.last_error()
            proc.recording_error = f"writing the CSVs: {self.error}"
        elif not self._child.alive():
            self.error = f"the CSV writer process ended early (exit {self._child.p.returncode})"
            proc.recording_error = self.error
        log = self._bus_log
        if log is not None and proc.recording_error is None:
            if log.errors or log.dropped:
                proc.recording_error = (f"writing bus.log: {log.errors} write error(s), {log.dropped} frame(s) "
                                        f"dropped ({log.last_error or 'shared ring full'})")
            elif not log.writer_alive():
                proc.recording_error = "writing bus.log: the writer process ended early"

    @property
    def thread(self) -> threading.Thread:
        return self._thread

    def _run(self) -> None:
        from runtime.realtime import background_thread
        budget = self.budget = background_thread()
        while not self._done.wait(self.period):
            budget.check()
            self._check()

    def close(self) -> dict:
        """Write what is left and close; returns {"rows": ..., "complete": ..., "error": ...}."""
        self._done.set()
        if self.proc is None:
            self._child.close()
            return {"rows": 0, "timing_rows": 0, "complete": False, "error": "never started"}
        self._thread.join(10)
        self._child.slots[CYCLES] = self.proc.cycles
        end = self._child.close()
        if self._child.errors():
            self.error = self._child.last_error()
        elif end is None:
            self.error = self.error or f"the CSV writer process ended early (exit {self._child.p.returncode})"
        end = end or {"rows": self._child.slots[ROWS_WRITTEN], "timing_rows": self._child.slots[TIMING_WRITTEN]}
        return {"rows": end["rows"], "timing_rows": end["timing_rows"],
                "complete": self.error is None and end["rows"] == self.proc.cycles, "error": self.error}
