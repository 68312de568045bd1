"""`hil bench`: jitter, latency, step cost and lockstep speed, each against a baseline of the same run."""
from __future__ import annotations

import json
from pathlib import Path

from controller.errors import ConfigError
from drivers.bus import add_bus_options, bus_argv, bus_config_from_args, resolve
from hil.offline.bench import run_bench


def add_subparser(sub) -> None:
    p = sub.add_parser("bench", help="measure loop jitter, latency, step cost and lockstep speed (docs/performance.md)")
    add_bus_options(p)
    p.add_argument("--seconds", type=float, default=60.0, help="length of each jitter run [s] (default 60)")
    p.add_argument("--rates", default="1000,2000", help="control rates [Hz], comma-separated (default 1000,2000)")
    p.add_argument("--json", default="runs/bench.json", help="where the figures are written (default runs/bench.json)")
    p.set_defaults(func=run)


def run(args) -> int:
    try:
        rates = [float(x) for x in args.rates.split(",")]
    except ValueError:
        raise ConfigError(f"--rates {args.rates!r}: expected numbers separated by commas") from None
    if args.seconds < 6.0:
        raise ConfigError(f"--seconds {args.seconds}: must be >= 6 (the controller's run covers the travel phase)")
    kw = resolve(bus_config_from_args(args))
    res = run_bench(bus_argv(kw), kw, args.seconds, rates, out=lambda s: print(s, flush=True))
    path = Path(args.json)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(res, indent=2))
    print(json.dumps(res, indent=2))
    print(f"written to {path}")
    return 0
