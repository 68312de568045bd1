"""`hil watch [--key K] [--raw]`: subscribe to a rig's live telemetry over Zenoh."""
from __future__ import annotations

import json
import sys
import threading
import time

from controller.errors import ConfigError
from runtime.config import TelemetryConfig
from runtime.telemetry import zenoh_config
from hil.commands.common import seconds
from hil.watch import Feed, WatchState, flat_lines, raw_line

DEFAULT_CONNECT = f"{TelemetryConfig.listen},{TelemetryConfig.rig_listen}"


def add_zenoh_options(p) -> None:
    """The subscriber side's Zenoh options (hil watch, hil foxglove)."""
    p.add_argument("--key", default=None, help="key expression (default <prefix>/<rig>/** , e.g. hil/crane1/**)")
    p.add_argument("--rig-name", default=TelemetryConfig.rig_name, help="rig name (default crane1)")
    p.add_argument("--zenoh-config", metavar="FILE", help="Zenoh's own JSON5 config (replaces the options below)")
    p.add_argument("--zenoh-mode", choices=("peer", "client"), default="peer")
    p.add_argument("--zenoh-connect", default=DEFAULT_CONNECT, metavar="ENDPOINTS",
                   help=f"where the processes listen (default {DEFAULT_CONNECT})")
    p.add_argument("--zenoh-listen", default="", metavar="ENDPOINTS", help="also listen here (processes may connect)")
    p.add_argument("--duration", type=seconds, metavar="S", help="stop after S seconds (default: until Ctrl-C)")


def open_zenoh(args):
    """(session, TelemetryConfig, key) from add_zenoh_options' arguments, with a clear error."""
    import zenoh
    cfg = TelemetryConfig(mode=args.zenoh_mode, connect=args.zenoh_connect, rig_name=args.rig_name,
                          config_file=args.zenoh_config or "")
    try:
        session = zenoh.open(zenoh_config(cfg, args.zenoh_listen))
    except ConfigError:
        raise
    except Exception as exc:
        where = (f"config file {cfg.config_file!r}" if cfg.config_file else
                 f"connect {cfg.connect!r}" + (f", listen {args.zenoh_listen!r}" if args.zenoh_listen else ""))
        raise ConfigError(f"cannot open a Zenoh session ({where}): {exc}; check --zenoh-connect/--zenoh-listen/"
                          "--zenoh-config") from None
    key = args.key or cfg.key("**")
    try:
        zenoh.KeyExpr(key)
    except Exception as exc:
        session.close()
        raise ConfigError(f"--key {key!r}: not a Zenoh key expression ({str(exc).split(' at ')[0]})") from None
    return session, cfg, key


class Subscription:
    """A zenoh-ext advanced subscriber on `key`, feeding a hil.watch.Feed: history from the publishers'
    caches for a late joiner, misses reported (and recovered from the caches) by sequence number.

    zenoh 1.10 delivers that history to a subscriber declared after the publisher, but one that was
    waiting before the publisher came up (a viewer started before the run) got its samples only from
    where the connection stood: 0.31-0.39 s into the run in 3 of 3 tries here (and 1 of 3
    declared only once the publisher's liveliness token came). So when the Feed sees a
    run first past its start, the next `poll()` declares the subscriber again, now after the
    publisher, and the Feed drops what comes twice. Call `poll()` from the main thread a few times a
    second (never from a Zenoh callback: declaring there could wait on the callback itself)."""

    def __init__(self, session, key: str, emit, hold_s: float = 2.0):
        import zenoh.ext as zx
        self._zx, self.session, self.key = zx, session, key
        self.feed = Feed(emit, hold_s)
        self.zenoh_misses = 0                     # samples the publishers' sequence numbers say we missed
        self._lock = threading.Lock()
        self._want_rejoin = False
        self._sub = self._miss = None
        self._declare()

    def _declare(self) -> None:
        zx = self._zx
        old = (self._sub, self._miss)
        self._sub = zx.declare_advanced_subscriber(self.session, self.key, self._on_sample,
                                                   history=zx.HistoryConfig(detect_late_publishers=True),
                                                   recovery=zx.RecoveryConfig(heartbeat=True))
        self._miss = self._sub.sample_miss_listener(self._on_miss)
        for h in old:
            if h is not None:
                h.undeclare()

    def _on_miss(self, miss) -> None:
        with self._lock:
            self.zenoh_misses += miss.nb

    def _on_sample(self, s) -> None:
        raw = s.payload.to_bytes()
        try:
            payload = json.loads(raw)
        except ValueError:
            payload = {"undecodable": raw.hex()}
        with self._lock:                          # Zenoh calls back from several threads
            if self.feed.put(str(s.key_expr), payload, raw, time.monotonic()):
                self._want_rejoin = True

    def poll(self) -> None:
        with self._lock:
            self.feed.flush(time.monotonic())
            rejoin, self._want_rejoin = self._want_rejoin, False
        if rejoin:
            self._declare()

    def finish(self) -> None:
        """Pass everything still held (counted as missed): nothing received is left unshown."""
        with self._lock:
            self.feed.flush(float("inf"))

    def summary(self) -> str:
        with self._lock:
            return f"{self.feed.summary()}; {self.zenoh_misses} reported missing by Zenoh"

    def undeclare(self) -> None:
        for h in (self._miss, self._sub):
            if h is not None:
                h.undeclare()


def parse_udp(target: str) -> tuple[str, int]:
    host, sep, port = target.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise ConfigError(f"--udp {target!r}: expected HOST:PORT, e.g. 127.0.0.1:9870")
    return host, int(port)


def add_subparser(sub) -> None:
    p = sub.add_parser("watch", help="live view of a running rig's telemetry (Zenoh)")
    p.add_argument("--raw", action="store_true", help="one JSON line per message on stdout, for piping")
    p.add_argument("--flat", action="store_true",
                   help="one flat JSON object per control cycle on stdout ({\"timestamp\", \"cycle\", columns...}), "
                        "for PlotJuggler's streamers")
    p.add_argument("--udp", metavar="HOST:PORT",
                   help="with --flat: send each line as a UDP datagram there instead (PlotJuggler's UDP server, "
                        "JSON protocol), e.g. 127.0.0.1:9870")
    add_zenoh_options(p)
    p.set_defaults(func=run)


def run(args) -> int:
    import zenoh
    if args.udp and not args.flat:
        raise ConfigError("--udp needs --flat (it sends the flat per-cycle lines)")
    udp = None
    if args.udp:
        import socket
        host, port = parse_udp(args.udp)
        if host not in ("127.0.0.1", "localhost", "::1"):
            print(f"warning: --udp {args.udp}: telemetry leaves this host", file=sys.stderr, flush=True)
        udp = (socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET, socket.SOCK_DGRAM), (host, port))
    state = WatchState()
    lock = threading.Lock()

    def line_out(text: str) -> None:    # one write per line, one writer at a time: lines never interleave
        with lock:
            sys.stdout.write(text + "\n")
            sys.stdout.flush()

    def on_sample(k, payload):          # in order and once each (hil.watch.Feed), under the Feed's lock
        if args.flat:
            if k.endswith("/telemetry"):
                for line in flat_lines(payload):
                    if udp:
                        udp[0].sendto(line.encode(), udp[1])
                    else:
                        line_out(line)
        elif args.raw:
            line_out(raw_line(k, payload))
        else:
            with lock:
                state.on_sample(k, payload)

    def on_status(s):                   # a status queryable's answer: the latest state, not a stream
        try:
            payload = json.loads(s.payload.to_bytes())
        except ValueError:
            return
        with lock:
            state.on_sample(str(s.key_expr), payload)

    def on_live(s):
        k, alive = str(s.key_expr), s.kind == zenoh.SampleKind.PUT
        if args.flat:
            return
        if args.raw:
            line_out(raw_line(k, liveliness="PUT" if alive else "DELETE"))
        else:
            with lock:
                state.on_liveliness(k, alive)

    session, cfg, key = open_zenoh(args)
    sub = Subscription(session, key, on_sample)
    live = session.liveliness().declare_subscriber(key, on_live, history=True)
    if not (args.raw or args.flat):
        print(f"watching {key} via {args.zenoh_config or args.zenoh_connect} (Ctrl-C to stop)", flush=True)
    end = time.monotonic() + args.duration if args.duration else None
    tty = sys.stdout.isatty()
    status_key = cfg.key("**")
    next_query = 0.0
    try:
        while end is None or time.monotonic() < end:
            time.sleep(0.25)
            sub.poll()
            if not (args.raw or args.flat) and time.monotonic() >= next_query:
                # ask the status queryables: a watcher that joins late learns the state at once
                next_query = time.monotonic() + 2.0
                try:
                    for reply in session.get(status_key, timeout=0.5):
                        if reply.ok is not None and str(reply.ok.key_expr).endswith("/status"):
                            on_status(reply.ok)
                except Exception:      # a query that fails is retried at the next refresh
                    pass
            if not (args.raw or args.flat):
                with lock:
                    view = state.render()
                if tty:
                    sys.stdout.write("\x1b[H\x1b[J" + view + "\n")
                    sys.stdout.flush()
    except KeyboardInterrupt:
        pass
    finally:
        sub.undeclare()
        sub.finish()
        report = sub.summary()
        live.undeclare()
        session.close()
    print(f"watch: {report}", file=sys.stderr, flush=True)
    if not (args.raw or args.flat) and not tty:
        print(state.render())
    return 0
