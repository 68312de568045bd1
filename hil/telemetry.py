"""Live telemetry over Eclipse Zenoh (docs/telemetry.md gives every key and message schema).

The control loop only offers items to a `BoundedWorker` (a deque append); the worker thread
batches and publishes them. If Zenoh cannot start, or a subscriber is slow or absent, telemetry
is dropped and counted, and the loop goes on. Messages are JSON (UTF-8) so that a plain zenoh
subscriber in any language can read them.
"""
from __future__ import annotations

import json
import sys
import time
from pathlib import Path

from controller.errors import ConfigError
from hil.config import TelemetryConfig, endpoints
from hil.offcycle import BoundedWorker

SCHEMA_VERSION = 1
# One row of hil/<rig>/telemetry: the cycle number, then the recorded columns, then the flags.
TELEMETRY_COLUMNS = ("cycle", "time", "trolley_position", "trolley_position_cmd", "position_error",
                     "trolley_velocity", "sway_angle", "sway_angle_cmd", "sliding", "disturbance_estimate",
                     "accel_ref", "current_cmd", "saturated")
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


class Telemetry:
    """Publisher for one process ("control" or "rig"). `status()` answers the status queryable."""

    def __init__(self, cfg: TelemetryConfig, process: str, listen: str, status, status_key: str, warn=None):
        self.cfg, self.process = cfg, process
        self._status = status
        self.session = None
        self.error: str | None = None
        self.messages = 0
        self.rows = 0
        self.put_errors = 0
        self._warn = warn or (lambda s: print(f"warning: {s}", file=sys.stderr, flush=True))
        try:
            import zenoh
            self.session = zenoh.open(zenoh_config(cfg, listen))
            self._pub = {name: self.session.declare_publisher(cfg.key(*name.split("/")),
                                                              congestion_control=zenoh.CongestionControl.DROP)
                         for name in ("telemetry", "timing", "events", "rig/state")}
            self._token = self.session.liveliness().declare_token(cfg.key("alive", process))
            self._queryable = self.session.declare_queryable(status_key, self._on_query)
        except ConfigError:
            raise
        except Exception as exc:           # Zenoh failing to start must not stop the loop
            self.error = f"{type(exc).__name__}: {exc}"
            self._warn(f"telemetry off: Zenoh did not start ({self.error}); the run goes on without it")
            self.session = None
        self.worker = BoundedWorker("telemetry", None, maxsize=cfg.queue_size, poll_s=cfg.batch_ms / 1000.0,
                                    batch=self._publish)

    @property
    def active(self) -> bool:
        return self.session is not None

    # -- called from the loop: never blocks -----------------------------------------
    def cycle(self, k: int, row: tuple, saturated: bool) -> None:
        self.worker.offer((0, k, row, saturated))

    def event(self, kind: str, text: str, **extra) -> None:
        self.worker.offer((1, {"t_wall": time.time(), "process": self.process, "kind": kind, "text": text, **extra}))

    def timing(self, figures) -> None:
        """`figures`: a dict, or a callable returning one (evaluated in the worker thread)."""
        self.worker.offer((2, figures))

    def rig_state(self, state: dict) -> None:
        self.worker.offer((3, state))

    # -- the worker thread -----------------------------------------------------------
    def _put(self, name: str, obj: dict) -> None:
        if self.session is None:
            return
        try:
            self._pub[name].put(json.dumps(obj))
            self.messages += 1
        except Exception:
            self.put_errors += 1

    def _publish(self, items: list) -> None:
        rows = []
        for it in items:
            kind = it[0]
            if kind == 0:
                _, k, row, sat = it
                rows.append([k, *row, bool(sat)])
            elif kind == 1:
                self._put("events", it[1])
            elif kind == 2:
                fig = it[1]() if callable(it[1]) else it[1]     # computed here, off the cycle
                self._put("timing", {"process": self.process, **fig})
            else:
                self._put("rig/state", it[1])
        for i in range(0, len(rows), MAX_ROWS_PER_MESSAGE):
            chunk = rows[i:i + MAX_ROWS_PER_MESSAGE]
            self._put("telemetry", {"v": SCHEMA_VERSION, "columns": TELEMETRY_COLUMNS, "rows": chunk})
            if self.session is not None:
                self.rows += len(chunk)

    def _on_query(self, query) -> None:
        try:
            body = {"process": self.process, **self._status()}
            query.reply(query.key_expr, json.dumps(body, default=str))
        except Exception as exc:
            self.put_errors += 1
            self.error = f"status query: {type(exc).__name__}: {exc}"

    def close(self) -> dict:
        self.worker.close()
        if self.session is not None:
            try:
                self._token.undeclare()
                self.session.close()
            except Exception as exc:
                self.error = f"close: {exc}"
        return self.stats()

    def stats(self) -> dict:
        w = self.worker.stats()
        return {"active": self.active, "error": self.error, "messages": self.messages, "rows_published": self.rows,
                "dropped": w["dropped"], "put_errors": self.put_errors, "worker_errors": w["errors"],
                "worker_last_error": w["last_error"]}
