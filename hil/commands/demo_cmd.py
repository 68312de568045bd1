"""`hil demo [--case N|all]`: the main job: virtual rig + real-time controller on the default bus."""
from __future__ import annotations

import os
import time

from drivers.bus import DEFAULT_LOCAL_CHANNEL, BusConfig, add_bus_options, bus_config_from_args, open_bus, resolve
from hil.commands.common import (case_list, add_config_options, add_telemetry_options, config_from_args, output_dir,
                                 parse_cases)
from hil.demo import Demo

# The virtual rig is a Python process on a desktop OS: a stall of a few ms (up to ~140 ms on a
# shared VM) now and then is normal there and is not the rig failing. The demo allows 50 control
# periods of sensor silence and a 250 ms virtual drive watchdog; `hil control` keeps the strict
# default of 5 periods and `hil rig` its 20 ms watchdog, for real rigs. --config decides the timeout.
DEMO_SENSOR_TIMEOUT_PERIODS = 50.0
DEMO_RIG_WATCHDOG_MS = 250.0


def add_subparser(sub) -> None:
    p = sub.add_parser("demo", help="the main job: virtual rig + real-time controller, Table II and timing")
    add_bus_options(p)
    add_config_options(p)
    add_telemetry_options(p, "listen")
    p.add_argument("--case", default="5", help=f"{case_list()} or all (default 5)")
    p.add_argument("--out", default="runs", help="where the demo's run folder goes (default runs/)")
    p.set_defaults(func=run)


def run(args) -> int:
    over = {} if args.config else {"safety": {"sensor_timeout_periods": DEMO_SENSOR_TIMEOUT_PERIODS}}
    exp = config_from_args(args, over)
    cases = parse_cases(args.case)
    kw = resolve(bus_config_from_args(args))
    if kw["interface"] == "crane_local" and kw["channel"] == DEFAULT_LOCAL_CHANNEL and not getattr(args, "channel", None):
        # a bus of this demo's own: two demos of one user at once never share one (-c crane to join one)
        kw["channel"] = f"demo-{os.getpid()}"
    open_bus(BusConfig(kw["interface"], kw["channel"], options={k: v for k, v in kw.items()
                                                                if k not in ("interface", "channel")})).shutdown()
    root = output_dir(args.out, "--out") / f"{time.strftime('%Y%m%d-%H%M%S')}-demo"
    return Demo(exp, kw, root, out=lambda s: print(s, flush=True), rig_watchdog_ms=DEMO_RIG_WATCHDOG_MS).run(cases)
