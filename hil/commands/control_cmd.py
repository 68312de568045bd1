"""`hil control --case N [--lockstep]`: the controller process on the bus."""
from __future__ import annotations

from pathlib import Path

from controller.errors import ConfigError

from drivers.bus import add_bus_options, bus_config_from_args, describe, open_bus, resolve
from hil.commands.common import (case_list, add_config_options, add_telemetry_options, config_from_args, parse_cases,
                                 rate_hz, seconds)
from hil.process.control import ControlRunConfig
from hil.process.session import default_run_dir, make_run_dir, run_control


def add_subparser(sub) -> None:
    p = sub.add_parser("control", help="run a control case against the rig over CAN")
    add_bus_options(p)
    add_config_options(p)
    add_telemetry_options(p, "listen")
    p.add_argument("--case", default="5", help=f"control case {case_list()} (default 5)")
    p.add_argument("--duration", type=seconds, metavar="S", help="experiment length [s] (default 15, the paper's)")
    p.add_argument("--rate", type=rate_hz, metavar="HZ", help="control rate [Hz] (default 1000)")
    p.add_argument("--lockstep", action="store_true",
                   help="against `hil rig --lockstep`: as fast as the bus allows, bit-identical runs")
    p.add_argument("--fault-reset", action="store_true", help="clear a latched rig FAULT before the run")
    p.add_argument("--run-dir", help="folder for the recording (default runs/<time>-case<N>, made unique)")
    p.add_argument("--force", action="store_true", help="reuse a non-empty --run-dir, overwriting its files")
    p.add_argument("--no-progress", action="store_true", help="no progress lines")
    p.add_argument("--dry-run", action="store_true",
                   help="bring the devices up and print their decoded values live, never enabling the drive "
                        "(until Ctrl-C, or --duration s); nothing is recorded")
    p.set_defaults(func=run)


def run(args) -> int:
    if args.dry_run:
        return dry_run_cmd(args)
    over = {}
    if args.duration is not None:
        over["trajectory"] = {"duration": args.duration}
    if args.rate is not None:
        over["control_rate_hz"] = args.rate
    exp = config_from_args(args, over)
    cases = parse_cases(args.case)
    if len(cases) != 1:
        raise ConfigError(f"--case {args.case}: `hil control` runs one case; `hil demo --case all` runs them all")
    (case,) = cases
    from drivers.device import measurement_model
    measurement_model(exp)        # reads the device's files (DBC, EDS): a bad one is refused before the run folder
    run_dir = make_run_dir(Path(args.run_dir) if args.run_dir else default_run_dir(case),
                           unique=not args.run_dir, force=args.force)
    bus_cfg = bus_config_from_args(args)
    kw = resolve(bus_cfg)
    bus = open_bus(bus_cfg)
    mode = "lockstep" if args.lockstep else f"real time at {exp.control_rate_hz:g} Hz"
    print(f"control: case {case}, {mode} on {describe(kw)}, recording to {run_dir}", flush=True)
    try:
        return run_control(exp, ControlRunConfig(case=case, lockstep=args.lockstep, fault_reset=args.fault_reset),
                           bus, run_dir, out=lambda s: print(s, flush=True), progress=not args.no_progress,
                           channel=str(kw.get("channel", "can0")).replace(" ", "_"))
    finally:
        bus.shutdown()


def dry_run_cmd(args) -> int:
    import signal

    from drivers.device import open_devices
    from hil.process.bringup import dry_run
    from runtime.recording import TappedBus
    over = {"control_rate_hz": args.rate} if args.rate is not None else {}
    exp = config_from_args(args, over)
    bus_cfg = bus_config_from_args(args)
    kw = resolve(bus_cfg)
    bus = open_bus(bus_cfg)
    stopped: list[str] = []
    old = {s: signal.signal(s, lambda n, f: stopped.append(signal.Signals(n).name)) for s in (signal.SIGINT, signal.SIGTERM)}
    print(f"control --dry-run on {describe(kw)}: the drive is never enabled", flush=True)
    try:
        devices = open_devices(TappedBus(bus, None), exp)     # an interface's echoes are not a second master
        return dry_run(exp, devices, args.duration, out=lambda s: print(s, flush=True), stop=lambda: bool(stopped))
    finally:
        for s, h in old.items():
            signal.signal(s, h)
        bus.shutdown()
