"""`hil rig`: run the virtual rig on the bus until stopped."""
from __future__ import annotations

from drivers.bus import add_bus_options, bus_config_from_args, describe, open_bus, resolve
from hil.commands.common import bounded, add_config_options, add_telemetry_options, config_from_args, seconds
from virtual_rig.process import RigRunConfig, serve

watchdog_ms = bounded(float, 1.0, 10000.0, "watchdog in ms (1 to 10000)")
after_s = bounded(float, 0.0, 7 * 86400.0, "time in s (0 to 7 days)")


def add_subparser(sub) -> None:
    p = sub.add_parser("rig", help="emulate the rig (drive, encoder, PSD camera) on the CAN bus")
    add_bus_options(p)
    add_config_options(p)
    add_telemetry_options(p, "rig_listen")
    p.add_argument("--lockstep", action="store_true", help="advance one control period per DRIVE_CMD")
    p.add_argument("--watchdog-ms", type=watchdog_ms, help="drive watchdog [ms] (real-time; default drive.watchdog_ms, 20)")
    p.add_argument("--inject-fault-at", type=after_s, metavar="S", help="latch an INJECTED fault S s after ENABLE")
    p.add_argument("--inject-fault", choices=("drive", "heartbeat"), default="drive",
                   help="what fails at --inject-fault-at: the drive (FAULT, EMCY on CiA 402) or, on an emulated "
                        "CiA 402 drive, its heartbeat (the node stops sending it)")
    p.add_argument("--duration", type=seconds, metavar="S", help="stop by itself after S s")
    p.set_defaults(func=run)


def run(args) -> int:
    exp = config_from_args(args, {"drive": {"watchdog_ms": args.watchdog_ms}} if args.watchdog_ms is not None else None)
    bus_kw = resolve(bus_config_from_args(args))
    run_cfg = RigRunConfig(lockstep=args.lockstep, inject_fault_at=args.inject_fault_at,
                           inject_fault=args.inject_fault, duration=args.duration)
    bus = open_bus(bus_config_from_args(args))
    print(f"rig: {'lockstep' if args.lockstep else 'real-time'} on {describe(bus_kw)}, scenario '{exp.scenario}'",
          flush=True)
    serve(exp.rig_process(), run_cfg, bus, out=lambda s: print(s, flush=True))
    return 0
