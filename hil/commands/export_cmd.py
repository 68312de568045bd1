"""`hil export RUN_DIR --mcap`: a recorded run as one MCAP file (Foxglove, PlotJuggler)."""
from __future__ import annotations

from pathlib import Path

from controller.errors import ConfigError
from hil.commands.common import output_file


def add_subparser(sub) -> None:
    p = sub.add_parser("export", help="convert a run folder (e.g. to MCAP for Foxglove / PlotJuggler)")
    p.add_argument("run_dir", help="run folder written by `hil control` or `hil demo`")
    p.add_argument("--mcap", action="store_true", required=True,
                   help="write RUN_DIR/run.mcap: every cycle, event and CAN frame (raw and DBC-decoded), "
                        "JSON Schemas with units, config and versions as metadata")
    p.add_argument("--out", help="file to write instead of RUN_DIR/run.mcap")
    p.set_defaults(func=run)


def run(args) -> int:
    try:
        from hil.offline.mcap_export import export_mcap
        import mcap  # noqa: F401
    except ImportError:
        raise ConfigError("hil export --mcap needs the mcap package: pip install 'crane-hil[mcap]'") from None
    if args.out:
        output_file(args.out, "--out")
    print(f"export: {args.run_dir}: writing every cycle, event and frame to MCAP ...", flush=True)
    try:
        path, counts = export_mcap(Path(args.run_dir), Path(args.out) if args.out else None)
    except OSError as exc:
        raise ConfigError(f"cannot write {exc.filename or args.out or 'the MCAP file'}: {exc.strerror or exc}") from None
    print(f"{path}: " + ", ".join(f"{t} {n}" for t, n in counts.items()))
    print("open it in Foxglove (File > Open local file) or PlotJuggler (its MCAP loader)")
    return 0
