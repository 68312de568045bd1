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
from hil.watch import WatchState, flat_lines, raw_line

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

    def on_sample(s):
        k = str(s.key_expr)
        try:
            payload = json.loads(s.payload.to_bytes())
        except ValueError:
            payload = {"undecodable": s.payload.to_bytes().hex()}
        if args.flat:
            if k.endswith("/telemetry"):
                with lock:      # Zenoh calls back from several threads: one whole line at a time
                    for line in flat_lines(payload):
                        if udp:
                            udp[0].sendto(line.encode(), udp[1])
                        else:
                            print(line, flush=True)
        elif args.raw:
            with lock:          # Zenoh calls back from several threads: one whole line at a time
                print(raw_line(k, payload), flush=True)
        else:
            with lock:
                state.on_sample(k, payload)

    def on_live(s):
        k, alive = str(s.key_expr), s.kind == zenoh.SampleKind.PUT
        if args.flat:
            return
        if args.raw:
            with lock:
                print(raw_line(k, liveliness="PUT" if alive else "DELETE"), flush=True)
        else:
            with lock:
                state.on_liveliness(k, alive)

    session, cfg, key = open_zenoh(args)
    sub = session.declare_subscriber(key, on_sample)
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
            if not (args.raw or args.flat) and time.monotonic() >= next_query:
                # ask the status queryables: a watcher that joins late learns the state at once
                next_query = time.monotonic() + 2.0
                try:
                    for reply in session.get(status_key, timeout=0.5):
                        if reply.ok is not None and str(reply.ok.key_expr).endswith("/status"):
                            on_sample(reply.ok)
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
        live.undeclare()
        session.close()
    if not (args.raw or args.flat) and not tty:
        print(state.render())
    return 0
