"""`hil scan`: list what is on the bus without sending anything (hil/process/bringup.py)."""
from __future__ import annotations

import json
import sys
from pathlib import Path

from drivers.bus import add_bus_options, bus_config_from_args, describe, open_bus, resolve
from hil.commands.common import add_config_options, config_from_args, seconds

CRANE_DBC = Path(__file__).resolve().parents[2] / "drivers" / "crane.dbc"


def add_subparser(sub) -> None:
    p = sub.add_parser("scan", help="listen and list the bus: identifiers, rates, CANopen nodes, DBC-decoded values")
    add_bus_options(p)
    add_config_options(p)
    p.add_argument("--duration", type=seconds, default=3.0, metavar="S", help="how long to listen (default 3 s)")
    p.add_argument("--dbc", action="append", default=[], metavar="FILE",
                   help="decode with this DBC too (repeatable); [device.dbc] file and crane.dbc are always used")
    p.add_argument("--json", action="store_true", help="print the result as one JSON line at the end")
    p.set_defaults(func=run)


def run(args) -> int:
    from hil.process.bringup import load_dbcs, scan
    exp = config_from_args(args)
    dbcs = [Path(f) for f in args.dbc]
    if exp.device.dbc.file:
        dbcs.append(Path(exp.device.dbc.file))
    dbcs = load_dbcs([*dbcs, CRANE_DBC])        # before the bus: a DBC that cannot be read is refused
    bus_cfg = bus_config_from_args(args)
    kw = resolve(bus_cfg)
    bus = open_bus(bus_cfg)
    # --json: the JSON alone on stdout (for a pipe), the running text on stderr
    say = (lambda s: print(s, file=sys.stderr, flush=True)) if args.json else (lambda s: print(s, flush=True))
    say(f"scan: listening on {describe(kw)} for {args.duration:g} s")
    try:
        res = scan(bus, args.duration, dbcs, out=say)
    finally:
        bus.shutdown()
    if args.json:
        print(json.dumps(res))
    return 0
