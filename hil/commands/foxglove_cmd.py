"""`hil foxglove`: the live Zenoh telemetry served as a Foxglove WebSocket (foxglove-sdk), loopback by default.

Channels: /crane/row (one message per control cycle, JSON Schema with units), /crane/timing,
/crane/event, /rig/state, and /<key> for anything else under the rig's key. Open Foxglove,
"Open connection" > Foxglove WebSocket > ws://127.0.0.1:8765 (docs/telemetry.md).
"""
from __future__ import annotations

import signal
import sys
import threading
import time

from controller.errors import ConfigError
from hil.commands.common import ip_host, output_file, port
from hil.commands.watch_cmd import Subscription, add_zenoh_options, open_zenoh
from hil.watch import sample_kind
from runtime.row import row_schema
from runtime.telemetry import invalid_sample

LOOPBACK = ("127.0.0.1", "localhost", "::1")


def add_subparser(sub) -> None:
    p = sub.add_parser("foxglove", help="serve the live telemetry to Foxglove (WebSocket, loopback by default)")
    p.add_argument("--host", type=ip_host, default="127.0.0.1", help="address to serve on (default 127.0.0.1: this host only)")
    p.add_argument("--port", type=port, default=8765, help="WebSocket port (default 8765)")
    p.add_argument("--mcap", metavar="FILE", help="also record what is served to this MCAP file")
    add_zenoh_options(p)
    p.set_defaults(func=run)


def _nullable(props: dict) -> dict:
    return {"type": "object", "properties": {k: {"type": ["number", "null"], "unit": "us"} for k in props}}


# the JSON Schemas of the known keys (docs/telemetry.md's table): every channel is advertised with
# its schema when the bridge starts, so a client connected before the run gets its first message too
SCHEMAS = {
    "/crane/timing": {"title": "crane_hil.Timing", "type": "object", "properties": {
        "process": {"type": "string"}, "run": {"type": "string"}, "cycle": {"type": "integer"},
        "cycles": {"type": "integer"}, "state": {"type": "string"},
        "wake_jitter_us": _nullable(("median", "p99", "max")), "compute_us": _nullable(("median", "max")),
        "latency_us": _nullable(("median", "max")),
        **{k: {"type": ["integer", "null"]} for k in ("overruns_total", "frames_rejected_total", "frames_lost_total",
                                                      "error_frames_total")}}},
    "/crane/event": {"title": "crane_hil.Event", "type": "object", "properties": {
        "t_wall": {"type": "number", "unit": "s", "description": "UNIX time of the event [s]"},
        "process": {"type": "string"}, "run": {"type": "string"}, "seq": {"type": "integer"},
        "kind": {"type": "string"}, "text": {"type": "string"}, "state": {"type": ["string", "null"]},
        "cycle": {"type": ["integer", "null"]}}},
    "/rig/state": {"title": "crane_hil.RigState", "type": "object", "properties": {
        "t": {"type": "number", "unit": "s"}, "trolley_position": {"type": "number", "unit": "m"},
        "sway_angle": {"type": "number", "unit": "rad"}, "crank_angle": {"type": "number", "unit": "rad"},
        "current": {"type": "number", "unit": "A"}, "drive_state": {"type": "string"}, "fault_code": {"type": "string"},
        "overruns": {"type": "integer"}, "plant_steps": {"type": "integer"}, "run": {"type": "string"}}},
}


class Bridge:
    """Zenoh samples in, Foxglove channel messages out (one channel per kind of key). Log times are
    the messages' own: a row at the run's t0 + its time, timing at its cycle's time, an event at its
    cycle's time (or its t_wall before the run), the run folder's one timeline; the rig's state
    when it arrives."""

    def __init__(self, foxglove, prefix: str):
        self.fg, self.prefix = foxglove, prefix.rstrip("/*")
        self.row = foxglove.Channel("/crane/row", schema=row_schema())
        self._channels: dict[str, object] = {t: foxglove.Channel(t, schema=sch) for t, sch in SCHEMAS.items()}
        self.counts: dict[str, int] = {}
        self.malformed = 0                # messages on the key that are not ours: counted, never served
        self._lock = threading.Lock()
        self._clock: dict[str, tuple[float, float]] = {}   # run -> (t0 [UNIX s], period [s])

    def _time_of(self, payload: dict) -> int | None:
        """A timing or event message's log time [ns]: its cycle on its run's timeline, if known."""
        clock = self._clock.get(str(payload.get("run")))
        cycle = payload.get("cycle")
        if clock and isinstance(cycle, int) and cycle >= 0:
            return int(round((clock[0] + cycle * clock[1]) * 1e9))
        t = payload.get("t_wall")
        return int(round(t * 1e9)) if isinstance(t, (int, float)) else None

    def _channel(self, topic: str):
        ch = self._channels.get(topic)
        if ch is None:
            ch = self._channels[topic] = self.fg.Channel(topic)       # schemaless JSON
        return ch

    def on_sample(self, key: str, payload: dict) -> None:
        with self._lock:
            sub = key[len(self.prefix):].lstrip("/") if key.startswith(self.prefix) else key
            if invalid_sample(sample_kind(key), payload) is not None:
                self.malformed += 1
                return
            if sub == "telemetry":
                cols = payload.get("columns") or []
                t0 = payload.get("t0")
                for r in payload.get("rows") or []:
                    row = dict(zip(cols, r))
                    if t0 is not None and row["cycle"] > 0:
                        self._clock[str(payload.get("run"))] = (t0, row["time"] / row["cycle"])
                    self.row.log(row, log_time=None if t0 is None else int(round((t0 + row["time"]) * 1e9)))
                    self.counts["/crane/row"] = self.counts.get("/crane/row", 0) + 1
                return
            topic = {"timing": "/crane/timing", "events": "/crane/event", "rig/state": "/rig/state"}.get(sub, "/" + sub)
            when = self._time_of(payload) if topic in ("/crane/timing", "/crane/event") else None
            self._channel(topic).log(payload, log_time=when)
            self.counts[topic] = self.counts.get(topic, 0) + 1


def run(args) -> int:
    try:
        import foxglove
    except ImportError:
        raise ConfigError("hil foxglove needs foxglove-sdk: pip install 'crane-hil[foxglove]'") from None
    if args.host not in LOOPBACK:
        print(f"warning: --host {args.host}: the telemetry is served beyond this host, to anyone who can reach "
              "that address (it carries no commands)", file=sys.stderr, flush=True)
    if args.mcap:
        output_file(args.mcap, "--mcap")
    session, cfg, key = open_zenoh(args)
    bridge = Bridge(foxglove, cfg.key(""))
    writer = foxglove.open_mcap(args.mcap, allow_overwrite=True) if args.mcap else None

    try:
        server = foxglove.start_server(name="crane-hil", host=args.host, port=args.port)
    except Exception as exc:             # foxglove-sdk raises its own error types (a busy port among them)
        session.close()
        if writer is not None:
            writer.close()
        raise ConfigError(f"cannot serve on ws://{args.host}:{args.port}: {exc} (another `hil foxglove`? "
                          "choose another --port)") from None
    sub = Subscription(session, key, bridge.on_sample)    # from the run's start: history, in order, once each
    print(f"foxglove: serving {key} on ws://{args.host}:{server.port} (Foxglove: Open connection > "
          f"Foxglove WebSocket); Ctrl-C to stop", flush=True)
    end = time.monotonic() + args.duration if args.duration else None
    stop = threading.Event()
    old = signal.signal(signal.SIGTERM, lambda *_: stop.set())      # SIGTERM ends it cleanly too (MCAP closed)
    try:
        while (end is None or time.monotonic() < end) and not stop.is_set():
            stop.wait(0.2)
            sub.poll()
    except KeyboardInterrupt:
        pass
    finally:
        sub.undeclare()
        sub.finish()
        session.close()
        server.stop()
        if writer is not None:
            writer.close()
        signal.signal(signal.SIGTERM, old)
    print("foxglove: served " + (", ".join(f"{t} {n}" for t, n in sorted(bridge.counts.items())) or "nothing")
          + (f"; dropped {bridge.malformed} malformed messages" if bridge.malformed else "")
          + f"; {sub.summary()}", flush=True)
    return 0
