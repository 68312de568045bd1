"""`hil` command line: one module per sub-command under hil/commands (cantools style)."""
from __future__ import annotations

import argparse
import sys

from controller.errors import HilError
from hil.provenance import version
from hil.commands import (bench_cmd, config_cmd, control_cmd, demo_cmd, export_cmd, foxglove_cmd, report_cmd, rig_cmd,
                          scan_cmd, simulate_cmd, sweep_cmd, watch_cmd)

COMMANDS = (demo_cmd, simulate_cmd, sweep_cmd, rig_cmd, control_cmd, scan_cmd, report_cmd, export_cmd, watch_cmd,
            foxglove_cmd, bench_cmd, config_cmd)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="hil", description="crane-hil: HIL gateway over CAN for anti-sway crane control")
    parser.add_argument("--debug", action="store_true", help="show tracebacks on errors")
    parser.add_argument("--version", action="version", version=f"%(prog)s (crane-hil) {version()}",
                        help="print crane-hil's version and exit")
    sub = parser.add_subparsers(dest="command", required=True)
    for mod in COMMANDS:
        mod.add_subparser(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except HilError as exc:
        if args.debug:
            raise
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
