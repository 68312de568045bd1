"""The recording's writers, each in a process of its own (`python -m runtime.recording_writer KIND FD`;
runtime/offprocess.py says why and how). KIND `csv`: timeseries.csv and timing.csv from the rows the
loop stores in shared memory; `buslog`: bus.log from the ring of frames the tapped bus stores there.

Both write every `period` s and flush, so the files on disk are whole lines while the run goes (a
write that fails, e.g. on a full disk, is cut back to the last whole line: `WholeLines`). When
stdin closes they write everything left: at the parent's close, or after its death, when the rows it
completed (their time is set) and every frame it stored are written all the same.
"""
from __future__ import annotations

import csv
import io
import json
import math
import mmap
import os
import select
import signal
import struct
import sys
from pathlib import Path

from runtime.offprocess import FINAL, FIRST_FREE, HEADER_BYTES, set_error, slots

# csv slots
CYCLES = FIRST_FREE          # parent: rows 0..CYCLES-1 are complete
ROWS_WRITTEN = FIRST_FREE + 1
TIMING_WRITTEN = FIRST_FREE + 2
# buslog slots
FRAMES_STORED = FIRST_FREE       # parent: frames stored in the ring so far
FRAMES_WRITTEN = FIRST_FREE + 1  # child: frames taken from the ring (written or failed)

# one frame: timestamp [s], arbitration id, flags, dlc, data length, data (CAN FD: up to 64 bytes)
FRAME = struct.Struct("<dIHBB64s")
EXT, RX, ERR, RTR, FD, BRS, ESI = (1 << i for i in range(7))


def frame_flags(m) -> int:
    return ((EXT if m.is_extended_id else 0) | (RX if m.is_rx else 0) | (ERR if m.is_error_frame else 0)
            | (RTR if m.is_remote_frame else 0) | (FD if m.is_fd else 0) | (BRS if m.bitrate_switch else 0)
            | (ESI if m.error_state_indicator else 0))


class WholeLines:
    """A text file written with os.write on its own descriptor, in chunks of whole lines: a write that
    fails part-way (disk full) is cut back to the end of the last whole chunk, so a reader finds
    complete rows up to the failure, never half a row. (A buffered file would write the rest of a
    half-flushed buffer again at close.)"""

    def __init__(self, path: Path):
        self.fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        self.size = 0

    def write(self, text: str) -> None:
        data = memoryview(text.encode())
        done = 0
        try:
            while done < len(data):
                done += os.write(self.fd, data[done:])
        except OSError:
            if done:
                os.ftruncate(self.fd, self.size)     # shrinking needs no space
                os.lseek(self.fd, self.size, os.SEEK_SET)
            raise
        self.size += len(data)

    def close(self) -> None:
        os.close(self.fd)


def csv_text(rows) -> str:
    buf = io.StringIO()
    csv.writer(buf).writerows(rows)
    return buf.getvalue()


class CsvWriter:
    def __init__(self, mem, spec: dict):
        self.mem, self.sl = mem, slots(mem)
        self.n, self.lag = spec["n_rows"], spec["timing_lag"]
        self.widths = (len(spec["columns"]), len(spec["timing_columns"]))
        size = self.n * self.widths[0] * 8
        flat = memoryview(mem)[HEADER_BYTES:]
        self.arrays = (flat[:size].cast("d"), flat[size:size + self.n * self.widths[1] * 8].cast("d"))
        self.files = []
        for name, cols in (("timeseries.csv", spec["columns"]), ("timing.csv", spec["timing_columns"])):
            f = WholeLines(Path(spec["run_dir"]) / name)
            self.files.append(f)
            f.write(csv_text([cols]))
        self.written = [0, 0]
        self.failed = False

    def step(self, final: bool, parent_died: bool) -> None:
        if self.failed:
            return
        done = min(self.n, self.sl[CYCLES])
        if parent_died:                   # rows the parent completed after its last count
            rows, w = self.arrays[0], self.widths[0]
            while done < self.n and not math.isnan(rows[done * w]):
                done += 1
        try:
            for j, (f, arr, w) in enumerate(zip(self.files, self.arrays, self.widths)):
                end = done if final or j == 0 else max(0, done - self.lag)
                start = self.written[j]
                if end <= start:
                    continue
                f.write(csv_text(arr[k * w:(k + 1) * w].tolist() for k in range(start, end)))
                self.written[j] = end
                self.sl[ROWS_WRITTEN + j] = end
        except (OSError, ValueError) as exc:
            self.failed = True
            set_error(self.mem, self.sl, f"{type(exc).__name__}: {exc}")

    def close(self) -> dict:
        for f in self.files:
            try:
                f.close()
            except OSError as exc:
                if not self.failed:
                    self.failed = True
                    set_error(self.mem, self.sl, f"{type(exc).__name__}: {exc}")
        return {"rows": self.written[0], "timing_rows": self.written[1]}


def asc_writer(can, path: Path):
    """python-can's ASCWriter, its start time made exact. ASC timestamps are relative to the header's
    "Begin Triggerblock" time, which has milliseconds only, and python-can 4.6 writes them without zero
    padding (".48" for 48 ms, which its own reader and CANoe read as 480 ms). Here the milliseconds
    are padded, and the start is the first frame's time cut to its millisecond, so header + relative
    time gives back every frame's absolute time to the microsecond (`can.LogReader(path,
    relative_timestamp=False)`; the header is in the host's local time, as python-can writes it)."""

    class ExactStart(can.ASCWriter):
        def _format_header_datetime(self, dt) -> str:
            return dt.strftime(self.FORMAT_DATE.format(f"{dt.microsecond // 1000:03d}"))

        def on_message_received(self, msg) -> None:
            if not self.header_written:      # opens the trigger block on the whole millisecond
                self.log_event("crane-hil: frames timed from the start of this millisecond",
                               math.floor(msg.timestamp * 1000) / 1000)
            super().on_message_received(msg)

    if path.name.lower().endswith(".gz"):
        import gzip
        return ExactStart(gzip.open(path, "wt"))
    return ExactStart(str(path))


class FrameWriter:
    def __init__(self, mem, spec: dict):
        import can
        self.can, self.mem, self.sl = can, mem, slots(mem)
        self.capacity, self.channel = spec["capacity"], spec["channel"]
        path = Path(spec["path"])
        self.out: WholeLines | None = None
        if path.suffix.lower() == ".log":           # candump, the default: whole lines even on a full disk
            self.out = WholeLines(path)
            self.buf = io.StringIO()
            self.writer = can.CanutilsLogWriter(self.buf, channel=self.channel)
        elif path.name.lower().endswith((".asc", ".asc.gz")):
            self.writer = asc_writer(can, path)
        else:
            self.writer = can.Logger(str(path))
        self.file = getattr(self.writer, "file", None)
        self.flush = path.suffix.lower() in (".asc", ".trc", ".csv", ".txt")
        self.taken = 0
        self.written = 0

    def step(self, final: bool, parent_died: bool) -> None:
        stored = self.sl[FRAMES_STORED]
        Message, mem = self.can.Message, self.mem
        while self.taken < stored:
            t, cid, fl, dlc, n, data = FRAME.unpack_from(mem, HEADER_BYTES + FRAME.size * (self.taken % self.capacity))
            self.taken += 1
            msg = Message(timestamp=t, arbitration_id=cid, is_extended_id=bool(fl & EXT), is_rx=bool(fl & RX),
                          is_error_frame=bool(fl & ERR), is_remote_frame=bool(fl & RTR), is_fd=bool(fl & FD),
                          bitrate_switch=bool(fl & BRS), error_state_indicator=bool(fl & ESI), dlc=dlc,
                          data=data[:n], channel=self.channel, check=False)
            try:
                self.writer.on_message_received(msg)
                self.written += 1
            except Exception as exc:      # counted, and the run stops on it (runtime/recording.py)
                set_error(mem, self.sl, f"{type(exc).__name__}: {exc}")
            self.sl[FRAMES_WRITTEN] = self.taken      # its place in the ring is free again
        self._write_out()
        if self.flush and self.file is not None:
            try:
                self.file.flush()
            except Exception as exc:
                set_error(mem, self.sl, f"{type(exc).__name__}: {exc}")

    def _write_out(self) -> None:
        if self.out is None:
            return
        text = self.buf.getvalue()
        self.buf.seek(0)
        self.buf.truncate()
        if text:
            try:
                self.out.write(text)
            except OSError as exc:
                self.written -= text.count("\n")      # those frames are not in the file
                set_error(self.mem, self.sl, f"{type(exc).__name__}: {exc}")

    def close(self) -> dict:
        try:
            self._write_out()
            self.writer.stop()
            if self.out is not None:
                self.out.close()
        except Exception as exc:
            set_error(self.mem, self.sl, f"{type(exc).__name__}: {exc}")
        return {"frames_written": self.written}


KINDS = {"csv": CsvWriter, "buslog": FrameWriter}


def main(argv: list[str]) -> int:
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    kind, fd = argv[1], int(argv[2])
    mem = mmap.mmap(fd, 0)
    os.close(fd)
    sl = slots(mem)
    spec = json.loads(sys.stdin.buffer.readline())
    try:
        writer = KINDS[kind](mem, spec)
    except Exception as exc:
        print(f"error {type(exc).__name__}: {exc}", flush=True)
        return 1
    print("ready", flush=True)
    period = float(spec["period"])
    while True:
        if select.select([0], [], [], period)[0] and not os.read(0, 4096):
            break                         # stdin closed: the parent ended the recording, or died
        writer.step(final=False, parent_died=False)
    writer.step(final=True, parent_died=sl[FINAL] != 1)
    stats = writer.close()
    try:
        print(json.dumps(stats), flush=True)
    except OSError:                       # the parent is gone: the files are what counts
        pass
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
