"""`hil simulate --case N|all`: the offline simulator (no bus), Table II next to the paper's."""
from __future__ import annotations

import time
from pathlib import Path

from hil.commands.common import add_config_options, config_from_args, parse_cases
from hil.offline.report import table_ii, write_csv, write_plots
from hil.offline.simulate import run_offline


def add_subparser(sub) -> None:
    p = sub.add_parser("simulate", help="run the paper's cases offline (controller + plant, no bus)")
    p.add_argument("--case", default="all", help="1-5 or all (default: all)")
    p.add_argument("--out", default="runs/simulate", help="folder for the CSV time series and plots")
    p.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    add_config_options(p)
    p.set_defaults(func=run)


def run(args) -> int:
    cfg = config_from_args(args)
    cases = parse_cases(args.case)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    results, data = {}, {}
    for case in cases:
        t0 = time.perf_counter()
        r = run_offline(cfg, case)
        wall = time.perf_counter() - t0
        results[case], data[case] = r.metrics, r.data
        write_csv(out / f"case{case}.csv", r.data)
        print(f"case {case}: {cfg.trajectory.duration:.0f} s simulated in {wall:.2f} s "
              f"({cfg.trajectory.duration / wall:.0f}x real time)")
    print()
    print(f"Table II, scenario '{cfg.scenario}' (sim) next to the paper's published values (paper):")
    print(table_ii(results))
    png = None if args.no_plots else write_plots(out / "plots.png", data)
    print(f"\ntime series: {out}/case*.csv" + (f"; plots: {png}" if png else
          ("" if args.no_plots else "; plots skipped (pip install 'crane-hil[plot]' for matplotlib)")))
    return 0
