"""Live telemetry over Eclipse Zenoh (docs/telemetry.md gives every key and message schema).

The control loop only offers items to a `BoundedWorker` (a deque append); the worker thread
batches them and hands them to a publisher process that owns the Zenoh session
(runtime/telemetry_publisher.py), so Zenoh never runs inside the control process. If Zenoh cannot
start, or a subscriber is slow or absent, telemetry is dropped and counted, and the loop goes on.
Messages are JSON (UTF-8) so that a plain zenoh
subscriber in any language can read them.
"""
from __future__ import annotations

import dataclasses
from array import array
import json
import math
import secrets
import select
import struct
import subprocess
import sys
import time
from pathlib import Path

from controller.errors import ConfigError
from runtime.config import TelemetryConfig, endpoints
from runtime.offcycle import BoundedWorker
from runtime.row import COLUMNS

SCHEMA_VERSION = 1
# One row of hil/<rig>/telemetry: the cycle number, then the recorded columns, then the flags.
TELEMETRY_COLUMNS = ("cycle", *COLUMNS, "saturated")
MAX_ROWS_PER_MESSAGE = 200


def zenoh_config(cfg: TelemetryConfig, listen: str):
    """A zenoh.Config: the user's JSON5 file as it is, or the safe local default built from `cfg`."""
    import zenoh
    if cfg.config_file:
        path = Path(cfg.config_file)
        if not path.is_file():
            raise ConfigError(f"telemetry.config_file {str(path)!r}: no such file")
        try:
            return zenoh.Config.from_file(str(path))
        except Exception as exc:
            raise ConfigError(f"telemetry.config_file {str(path)!r}: not a valid Zenoh config: {exc}") from None
    c = zenoh.Config()
    c.insert_json5("mode", json.dumps(cfg.mode))
    c.insert_json5("scouting/multicast/enabled", "false")    # nothing leaves the host unless asked
    c.insert_json5("listen/endpoints", json.dumps(endpoints(listen)))
    c.insert_json5("connect/endpoints", json.dumps(endpoints(cfg.connect)))
    # a peer that is not there yet (a viewer, the other process) is retried within a second
    c.insert_json5("connect/retry", '{"period_init_ms": 200, "period_max_ms": 1000, "period_increase_factor": 2}')
    return c


PUBLISHED = ("telemetry", "timing", "events", "rig/state")
ROW_WIDTH = len(TELEMETRY_COLUMNS)


def _number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def invalid_sample(kind: str, payload) -> str | None:
    """Why a received telemetry message is not one this project publishes (None: it is). Viewers
    count and drop the rest: any local Zenoh peer can put on the key (docs/telemetry.md)."""
    if not isinstance(payload, dict):
        return f"{kind}: not a JSON object"
    if kind == "telemetry":
        if payload.get("v") != SCHEMA_VERSION or payload.get("columns") != list(TELEMETRY_COLUMNS):
            return "telemetry: unknown version or columns"
        rows = payload.get("rows")
        if not isinstance(rows, list) or not rows or len(rows) > MAX_ROWS_PER_MESSAGE:
            return f"telemetry: rows must be a list of 1 to {MAX_ROWS_PER_MESSAGE}"
        last = -1
        for r in rows:
            if not (isinstance(r, list) and len(r) == ROW_WIDTH and isinstance(r[0], int) and not isinstance(r[0], bool)
                    and r[0] > last and isinstance(r[-1], bool) and all(_number(v) for v in r[1:-1])):
                return "telemetry: a row is not [cycle (increasing), finite numbers..., saturated]"
            last = r[0]
        if "t0" in payload and not _number(payload["t0"]):
            return "telemetry: t0 must be a finite number"
        return None
    if kind in ("timing", "status") and not isinstance(payload.get("process"), str):
        return f"{kind}: no process"
    if kind == "events" and not all(isinstance(payload.get(k), str) for k in ("process", "kind", "text")):
        return "events: process, kind and text must be strings"
    if kind == "rig/state" and not (all(_number(payload.get(k)) for k in ("t", "trolley_position", "sway_angle"))
                                    and all(isinstance(payload.get(k), str) for k in ("drive_state", "fault_code"))):
        return "rig/state: t, trolley_position, sway_angle must be finite numbers, drive_state and fault_code strings"
    return None


def _json_frame(name: str, obj) -> bytes:
    body = name.encode() + b"\t" + json.dumps(obj, default=str).encode()
    return b"J" + struct.pack("<I", len(body)) + body
STATUS_PERIOD_S = 0.2


class Telemetry:
    """Telemetry of one process ("control" or "rig"): a bounded queue and a worker thread here, the
    Zenoh session in a child process (runtime/telemetry_publisher.py). `status()` feeds the queryable."""

    def __init__(self, cfg: TelemetryConfig, process: str, listen: str, status, status_key: str, warn=None,
                 start_timeout_s: float = 20.0):
        self.cfg, self.process = cfg, process
        # in every message: viewers tell this process's messages from another publisher's on the key
        self.run_id = secrets.token_hex(6)
        self._status = status
        self.error: str | None = None
        self.messages = 0
        self._event_seq = 0
        self.rows = 0
        self.put_errors = 0
        self.close_timed_out = False
        self._last_status = 0.0
        self._warn = warn or (lambda s: print(f"warning: {s}", file=sys.stderr, flush=True))
        self._child = self._start(cfg, process, listen, status_key, start_timeout_s)
        self.started = self._child is not None
        self.worker = BoundedWorker("telemetry", None, maxsize=cfg.queue_size, poll_s=cfg.batch_ms / 1000.0,
                                    batch=self._publish, idle_calls=True)

    def _start(self, cfg, process, listen, status_key, timeout):
        if cfg.config_file and not Path(cfg.config_file).is_file():
            raise ConfigError(f"telemetry.config_file {cfg.config_file!r}: no such file")
        child = subprocess.Popen([sys.executable, "-m", "runtime.telemetry_publisher"], stdin=subprocess.PIPE,
                                 stdout=subprocess.PIPE)
        header = {"cfg": dataclasses.asdict(cfg), "process": process, "listen": listen, "status_key": status_key,
                  "run": self.run_id}
        answer = b""
        try:
            child.stdin.write(json.dumps(header).encode() + b"\n")
            child.stdin.flush()
            ready, _, _ = select.select([child.stdout], [], [], timeout)
            answer = child.stdout.readline().strip() if ready else b"error no answer within %d s" % timeout
        except OSError as exc:
            answer = f"error {exc}".encode()
        if answer == b"ready":
            return child
        self.error = answer.decode(errors="replace").removeprefix("error ") or "publisher process ended"
        where = (f"config file {cfg.config_file!r}" if cfg.config_file else f"listen {listen!r}"
                 + (f", connect {cfg.connect!r}" if cfg.connect else ""))
        self._warn(f"telemetry off: Zenoh did not start on {where} ({self.error}); the run goes on without it")
        child.kill()
        child.wait()
        return None

    @property
    def active(self) -> bool:
        return self._child is not None

    # -- called from the loop: never blocks -----------------------------------------
    def cycle(self, k: int, row: tuple, saturated: bool) -> None:
        self.worker.offer((0, k, row, saturated))

    def event(self, kind: str, text: str, **extra) -> None:
        # seq: this process's events are numbered from 0, so a viewer knows it has every one, in order
        self.worker.offer((1, {"t_wall": time.time(), "process": self.process, "run": self.run_id,
                               "seq": self._event_seq, "kind": kind, "text": text, **extra}))
        self._event_seq += 1

    def timing(self, figures) -> None:
        """`figures`: a dict, or a callable returning one (evaluated in the worker thread)."""
        self.worker.offer((2, figures))

    def rig_state(self, state: dict) -> None:
        self.worker.offer((3, state))

    def anchor(self, wall_clock_cycle0: float) -> None:
        """Cycle 0 on the wall clock [UNIX s]: every later row batch carries it as `t0`, so a viewer
        puts each row at t0 + its time (the run folder's timeline: hil/offline/mcap_export.py)."""
        self.worker.offer((4, wall_clock_cycle0))

    # -- the worker thread -----------------------------------------------------------
    def _publish(self, items: list) -> None:
        """Frames to the publisher: rows as packed doubles (cheap here: the GIL is shared with the
        loop), the rare rest as JSON; the publisher process does the JSON of the rows."""
        if self._child is None or (not items and time.monotonic() - self._last_status < STATUS_PERIOD_S):
            return
        rows = array("d")
        frames, n_rows, n_msgs = [], 0, 0
        for it in items:
            kind = it[0]
            if kind == 0:
                _, k, row, sat = it
                rows.append(k)
                rows.extend(row)
                rows.append(1.0 if sat else 0.0)
                n_rows += 1
            elif kind == 1:
                frames.append(_json_frame("events", it[1]))
            elif kind == 2:
                fig = it[1]() if callable(it[1]) else it[1]     # computed here, off the cycle
                frames.append(_json_frame("timing", {"process": self.process, "run": self.run_id, **fig}))
            elif kind == 3:
                frames.append(_json_frame("rig/state", {"run": self.run_id, **it[1]}))
            else:
                frames.append(_json_frame("anchor", it[1]))
        n_msgs = len(frames) + -(-n_rows // MAX_ROWS_PER_MESSAGE)
        if n_rows:
            data = rows.tobytes()
            frames.append(b"R" + struct.pack("<I", len(data)) + data)
        now = time.monotonic()
        if now - self._last_status >= STATUS_PERIOD_S:
            self._last_status = now
            try:
                frames.append(_json_frame("status", {"process": self.process, "run": self.run_id, **self._status()}))
            except Exception as exc:
                self.error = f"status: {type(exc).__name__}: {exc}"
        try:
            self._child.stdin.write(b"".join(frames))   # may block when Zenoh is slow: only this thread waits
            self._child.stdin.flush()
        except (OSError, ValueError) as exc:
            self.put_errors += 1
            self.error = f"publisher process ended ({exc})"
            self._child = None
            return
        self.messages += n_msgs
        self.rows += n_rows

    def close(self, timeout: float = 3.0) -> dict:
        """Flush and stop, bounded: a publisher that does not take what is queued within `timeout` s
        (a frozen subscriber, a stopped process) is killed, so the run's exit never waits on it."""
        finished = self.worker.close(timeout)
        child, self._child = self._child, None
        if child is not None and not finished:
            self.close_timed_out = True
            child.kill()                      # unblocks the worker's pipe write
            self.worker.close(timeout)
        if child is not None:
            try:
                child.stdin.close()           # the publisher withdraws its token and ends
                child.wait(timeout)
            except (OSError, ValueError, subprocess.TimeoutExpired):
                child.kill()
                child.wait()
        return self.stats()

    def stats(self) -> dict:
        w = self.worker.stats()
        return {"active": self.started, "error": self.error, "messages": self.messages,
                "rows_published": self.rows, "dropped": w["dropped"], "put_errors": self.put_errors,
                "worker_errors": w["errors"], "worker_last_error": w["last_error"],
                "close_timed_out": self.close_timed_out}
