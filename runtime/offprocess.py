"""Work done in a child process on memory shared with the control process.

Why a process: a writer thread in the control process competes with the loop for the interpreter
lock. Each time the loop releases it (every send, every receive) the writer takes it and the loop
waits for it back: formatting 250 CSV rows cost the loop 15-40 ms every 0.25 s on this host
(docs/performance.md). A child formats and writes on its own lock; the loop only stores numbers in
shared memory.

The shared memory is an anonymous memfd, reserved in full before the run (`posix_fallocate`: no
SIGBUS later), passed to `python -m runtime.recording_writer KIND FD`. Its header is `SLOTS` int64
counters, then an error text. The child reads one JSON line (its spec) on stdin, answers `ready` or
`error <text>` on stdout, and ends when its stdin closes: at `close()`, or when the control process
dies (kill -9), so it still writes out everything the parent recorded. It ignores SIGINT/SIGTERM,
which a terminal sends to the whole process group: the parent decides when recording ends.
"""
from __future__ import annotations

import json
import mmap
import os
import select
import subprocess
import sys
import time

SLOTS = 16
ERROR_BYTES = 512
HEADER_BYTES = SLOTS * 8 + ERROR_BYTES
# header slots (int64)
FINAL = 0          # parent: 1 once it has ended the recording normally
ERRORS = 1         # child: failed writes
ERROR_LEN = 2      # child: length of the latest error text
FIRST_FREE = 3     # the kinds' own slots start here



def slots(mem) -> memoryview:
    """The header's counters as int64. Each is read and written whole, with one aligned 8-byte load
    or store (memoryview's typed access): `struct.pack_into` writes byte by byte, and a reader then
    saw a counter half-written (0x00FF -> 0x0100 read as 0) and took a free ring for a full one."""
    return memoryview(mem)[:SLOTS * 8].cast("q")


def set_error(mem, sl: memoryview, text: str) -> None:
    """Child: note a failed write (counted, the latest text kept); `sl` = slots(mem)."""
    b = text.encode(errors="replace")[:ERROR_BYTES]
    mem[SLOTS * 8:SLOTS * 8 + len(b)] = b
    sl[ERROR_LEN] = len(b)
    sl[ERRORS] += 1


def error_text(mem, sl: memoryview) -> str | None:
    n = sl[ERROR_LEN]
    return bytes(mem[SLOTS * 8:SLOTS * 8 + n]).decode(errors="replace") if n else None


class SharedChild:
    """Parent side: the shared memory (`mem`, `size` bytes after the header) and the child process."""

    def __init__(self, kind: str, size: int, spec: dict, start_timeout_s: float = 30.0):
        fd = os.memfd_create(f"crane-{kind}", os.MFD_CLOEXEC)
        try:
            total = HEADER_BYTES + size
            os.ftruncate(fd, total)
            os.posix_fallocate(fd, 0, total)
            self.mem = mmap.mmap(fd, total)
            for a in range(0, total, 1 << 20):       # every page mapped now, not on first use in the loop
                self.mem[a:min(total, a + (1 << 20))] = bytes(min(total, a + (1 << 20)) - a)
            self.slots = slots(self.mem)
            self.p = subprocess.Popen([sys.executable, "-m", "runtime.recording_writer", kind, str(fd)],
                                      stdin=subprocess.PIPE, stdout=subprocess.PIPE, pass_fds=(fd,))
        finally:
            os.close(fd)
        self.kind, self._timeout, self._ready = kind, start_timeout_s, False
        self.p.stdin.write(json.dumps(spec).encode() + b"\n")
        self.p.stdin.flush()

    def started(self) -> None:
        """Wait for the child's answer; OSError naming what it could not do (open its file...)."""
        if self._ready:
            return
        line = self._line(self._timeout)
        if line != "ready":
            self._end(1.0)
            what = line[6:] if line.startswith("error ") else (line or "no answer")
            raise OSError(f"the {self.kind} writer process did not start: {what}")
        self._ready = True

    def _line(self, timeout: float) -> str:
        end = time.monotonic() + timeout
        buf = b""
        while not buf.endswith(b"\n"):
            left = end - time.monotonic()
            if left <= 0 or not select.select([self.p.stdout], [], [], left)[0]:
                break
            chunk = os.read(self.p.stdout.fileno(), 65536)
            if not chunk:
                break
            buf += chunk
        return buf.decode(errors="replace").strip()

    def alive(self) -> bool:
        return self.p.poll() is None

    def errors(self) -> int:
        return self.slots[ERRORS]

    def last_error(self) -> str | None:
        return error_text(self.mem, self.slots)

    def _end(self, timeout: float) -> None:
        try:
            self.p.stdin.close()
        except OSError:
            pass
        try:
            self.p.wait(timeout)
        except subprocess.TimeoutExpired:
            self.p.kill()
            self.p.wait()

    def close(self, timeout: float = 60.0) -> dict | None:
        """End the recording: the child writes what is left and reports; None if it could not."""
        if self.p.returncode is not None or not self._ready:
            self._end(1.0)
            return None
        self.slots[FINAL] = 1
        try:
            self.p.stdin.close()
        except OSError:
            pass
        line = self._line(timeout)
        self._end(5.0)
        try:
            return json.loads(line)
        except ValueError:
            return None
