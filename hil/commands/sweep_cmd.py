"""`hil sweep --case N [-n N]`: a case over N randomly perturbed rigs, offline, as distributions."""
from __future__ import annotations

import sys
from dataclasses import replace

from hil.commands.common import add_config_options, case_list, config_from_args, count, output_dir, parse_cases
from hil.offline.sweep import counterfactual_table, distribution_table, run_sweep, write_outputs


def add_subparser(sub) -> None:
    p = sub.add_parser("sweep", help="robustness: a case over N perturbed rigs, the distribution of Table II")
    p.add_argument("--case", default="5", help=f"{case_list()} or all (default 5)")
    p.add_argument("-n", type=count, help="number of scenarios (default [sweep] n, 1000)")
    p.add_argument("--seed", type=int, help="seed of the scenario draws (default [sweep] seed)")
    p.add_argument("--counterfactuals", action="store_true",
                   help="also rerun the same draws with one factor removed at a time (gust, drag, friction, camera) "
                        "and print the failure rate of each: what the failures are due to")
    p.add_argument("--out", default="runs/sweep", help="folder for the CSV, the worst scenarios' TOML and plots")
    add_config_options(p)
    p.set_defaults(func=run)


def run(args) -> int:
    exp = config_from_args(args)
    sw = exp.sweep
    if args.n is not None or args.seed is not None:
        exp = replace(exp, sweep=replace(sw, n=args.n if args.n is not None else sw.n,
                                         seed=args.seed if args.seed is not None else sw.seed))
    out = output_dir(args.out, "--out")
    for case in parse_cases(args.case):
        bar = _bar(f"case {case}")
        try:
            r = run_sweep(exp, case, progress=bar.update)
        finally:
            bar.close()
        print(distribution_table(r, exp))
        if args.counterfactuals:
            print(counterfactual_table(exp, r))
        paths = write_outputs(out, r, exp)
        worst = [p for p in paths if p.name.startswith("worst_")]
        print(f"all runs: {paths[0]}; replay the worst: hil simulate --config {worst[0]} --case {case}"
              if worst else f"all runs: {paths[0]}")
        print()
    return 0


class _bar:
    """tqdm over the simulated steps when it is installed (extra `bench`), else silence."""

    def __init__(self, desc: str):
        self.t = None
        try:
            from tqdm import tqdm
            self.t = tqdm(total=1, desc=desc, unit="step", unit_scale=True, file=sys.stderr, dynamic_ncols=True)
        except ImportError:
            pass
        self.last = 0

    def update(self, done: int, total: int) -> None:
        if self.t is not None:
            self.t.total = total
            self.t.update(done - self.last)
            self.last = done

    def close(self) -> None:
        if self.t is not None:
            self.t.close()
