"""`hil control --case N --lockstep`: the controller process on the bus."""
from __future__ import annotations

import time
from pathlib import Path

from controller.errors import ConfigError
from drivers.bus import add_bus_options, bus_config_from_args, describe, open_bus, resolve
from drivers.devices import RigLink
from hil.commands.common import add_config_options, config_from_args, parse_cases
from hil.control import ControlRunConfig, run_control


def add_subparser(sub) -> None:
    p = sub.add_parser("control", help="run a control case against the rig over CAN")
    add_bus_options(p)
    add_config_options(p)
    p.add_argument("--case", default="5", help="control case 1-5 (default 5)")
    p.add_argument("--lockstep", action="store_true", help="against `hil rig --lockstep` (required for now)")
    p.add_argument("--run-dir", help="folder for the recording (default runs/<time>-case<N>)")
    p.set_defaults(func=run)


def run(args) -> int:
    exp = config_from_args(args)
    (case,) = parse_cases(args.case)
    if not args.lockstep:
        raise ConfigError("--lockstep: the real-time loop is not implemented yet; run with --lockstep")
    run_dir = Path(args.run_dir) if args.run_dir else Path("runs") / f"{time.strftime('%Y%m%d-%H%M%S')}-case{case}"
    bus_cfg = bus_config_from_args(args)
    bus = open_bus(bus_cfg)
    run_dir.mkdir(parents=True, exist_ok=True)
    print(f"control: case {case}, lockstep on {describe(resolve(bus_cfg))}, recording to {run_dir}", flush=True)
    try:
        return run_control(exp, ControlRunConfig(case=case, run_dir=run_dir), RigLink(bus),
                           out=lambda s: print(s, flush=True))
    finally:
        bus.shutdown()
