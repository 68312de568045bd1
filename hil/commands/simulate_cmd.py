"""`hil simulate --case N|all`: the offline simulator (no bus), Table II next to the paper's."""
from __future__ import annotations

import sys
import time

from controller.cases import PAPER_CASES
from hil.commands.common import case_list, add_config_options, config_from_args, output_dir, parse_cases
from hil.offline.figures import have_matplotlib, write_case_figures
from hil.offline.report import table_ii, write_csv
from hil.offline.simulate import run_offline


def add_subparser(sub) -> None:
    p = sub.add_parser("simulate", help="run the paper's cases offline (controller + plant, no bus)")
    p.add_argument("--case", default="all", help=f"{case_list()} or all (default: all)")
    p.add_argument("--out", default="runs/simulate", help="folder for the CSV time series and figures")
    p.add_argument("--no-plots", action="store_true", help="skip the PNG figures")
    p.add_argument("--findings", action="store_true",
                   help="check the paper's Section IV findings and Table II ordering (needs --case all); "
                        "prints a Markdown table (docs/scenarios.md)")
    p.add_argument("--robustness", action="store_true",
                   help="with --findings: repeat them with the scenario's parameters moved +-20 %% (24 points)")
    add_config_options(p)
    p.set_defaults(func=run)


def print_findings(cfg, cases, results, data, with_robustness: bool) -> None:
    from hil.offline.findings import evaluate, findings_table, robustness
    from hil.offline.simulate import figures_of
    found = evaluate(figures_of(cfg, {c: (data[c], results[c]) for c in cases}))
    print(f"\nSection IV findings, scenario '{cfg.scenario}' (hil simulate --case all --findings):\n")
    print(findings_table(found))
    if with_robustness:
        def progress(i, n):
            print(f"robustness: {i}/{n} perturbed scenarios", end="\r" if sys.stdout.isatty() and i < n else "\n",
                  flush=True)
        rb = robustness(cfg, figures_of, found, progress=progress)
        held = [f for f in found if f.holds]
        print(f"\n\nWith the scenario's parameters moved +-20 % ({rb.points} points: each of "
              "trolley_mass, trolley_damping, coulomb_friction, static_friction, stribeck_velocity, "
              "actuator_torque alone to -20 % and +20 %, and 12 random points in the box), "
              f"all {len(held)} findings that hold here hold together at {rb.all_hold} of {rb.points} "
              f"points ({rb.all_hold / rb.points:.0%}). Per finding:\n")
        print("| finding | holds at nominal | holds at |\n|---|---|---|")
        for f in found:
            print(f"| {f.key} | {'yes' if f.holds else 'no'} | {rb.per_finding[f.key]} / {rb.points} |")


def run(args) -> int:
    cfg = config_from_args(args)
    cases = parse_cases(args.case)
    if args.findings and not set(PAPER_CASES) <= set(cases):
        print("error: --findings compares the paper's five cases: use --case all", file=sys.stderr)
        return 2
    out = output_dir(args.out, "--out")
    results, data = {}, {}
    for case in cases:
        print(f"case {case}: simulating {cfg.trajectory.duration:g} s ...", flush=True)   # a second or more each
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
    if args.findings:
        print_findings(cfg, PAPER_CASES, results, data, args.robustness)
    window = next(iter(results.values())).arrival_window
    pngs = [] if args.no_plots else write_case_figures(out, data, cfg, window)
    print(f"\ntime series: {out}/case*.csv" + (f"; figures (Figs. 8-16): {out}/fig_*.png" if pngs else
          ("" if args.no_plots or have_matplotlib() else "; figures skipped (pip install 'crane-hil[plot]' for matplotlib)")))
    return 0
