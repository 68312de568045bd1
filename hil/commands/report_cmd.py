"""`hil report RUN_DIR`: the metrics and timing of a recorded run, and its plots written again."""
from __future__ import annotations

import json
import sys
from pathlib import Path

from controller.errors import ConfigError
from hil.commands.common import output_dir
from hil.config import load_config
from hil.offline.figures import write_case_figures, write_overlay, write_timing_figure
from hil.offline.report import frames_text, read_csv, table_ii, timing_text
from hil.offline.simulate import metrics_of, run_offline


def add_subparser(sub) -> None:
    p = sub.add_parser("report", help="metrics, timing and plots of a recorded run folder")
    p.add_argument("run_dir", nargs="+", help="run folder(s) written by `hil control` or `hil demo`; with several, "
                   "also their Table II side by side and one overlay figure")
    p.add_argument("--out", metavar="DIR", help="with several runs: where fig_runs_compared.png goes "
                   "(default: the first run's folder)")
    p.set_defaults(func=run)


def write_figures(run_dir: Path, result: dict, exp, data) -> str:
    """Figs. 8-13 of the run, and the run over the offline simulator of the same case and configuration."""
    if not len(data["time"]):
        return "figures: none (no data recorded)"
    case, tr = result["case"], exp.trajectory
    window = exp.metrics.arrival_window(tr.t_travel, tr.duration)
    stop = None if result["complete"] else float(data["time"][-1])
    pngs = write_case_figures(run_dir, {case: data}, exp, window, {case: stop}, {case: run_title(result, exp)})
    if not pngs:
        return "figures: skipped (pip install 'crane-hil[plot]' for matplotlib)"
    kind = "lockstep" if result["timing"].get("mode") == "lockstep" else "real time"
    ov = write_overlay(run_dir / "fig_overlay.png", case, data, run_offline(exp, case).data,
                       (f"{kind} over the bus", "offline simulator"), window, stop)
    more = []
    if (run_dir / "timing.csv").is_file():
        timing = read_csv(run_dir / "timing.csv")
        more.append(write_timing_figure(run_dir / "fig_timing.png", case, data, timing, exp, window,
                                        run_title(result, exp), stop))
    return "figures: " + ", ".join(str(p) for p in [*pngs, ov, *more])


def run_title(result: dict, exp) -> str:
    """What a figure is of: case, scenario, mode, backends, result."""
    mode = "lockstep" if result["timing"].get("mode") == "lockstep" else f"real time {exp.control_rate_hz:g} Hz"
    dev = exp.device
    return (f"case {result['case']}, scenario {exp.scenario}, {mode}, drive {dev.drive} / sway sensor "
            f"{dev.sway_sensor}: {result['result']}")


def load_run(run_dir: Path) -> tuple[dict, object, dict]:
    """(result.json, the run's configuration, timeseries.csv), each checked with a clear error."""
    for name in ("result.json", "timeseries.csv", "config.toml"):
        if not (run_dir / name).is_file():
            hint = ("; the run did not finish (killed?): its timeseries.csv and bus.log are readable directly"
                    if name == "result.json" and (run_dir / "timeseries.csv").is_file() else "")
            raise ConfigError(f"{run_dir}: not a run folder (no {name}){hint}")
    try:
        result = json.loads((run_dir / "result.json").read_text())
        for key in ("case", "result", "complete", "timing"):
            if key not in result:
                raise ValueError(f"no {key!r}")
    except (ValueError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{run_dir / 'result.json'}: not a result this tool wrote ({exc}); "
                          "the CSVs and bus.log may still be read directly") from None
    exp = load_config(run_dir / "config.toml")
    try:
        data = read_csv(run_dir / "timeseries.csv")
        if "time" not in data:
            raise ValueError("no 'time' column")
    except (ValueError, StopIteration, UnicodeDecodeError) as exc:
        raise ConfigError(f"{run_dir / 'timeseries.csv'}: not a time series this tool wrote ({exc or 'empty'})") from None
    return result, exp, data


def report(run_dir: Path) -> str:
    result, exp, data = load_run(run_dir)
    lines = [f"{run_dir}: case {result['case']}, {result['result']}, {len(data['time'])} cycles"]
    if result["complete"]:
        lines.append(table_ii({result["case"]: metrics_of(exp, data)}))   # recomputed from the recording
    else:
        lines.append("  (stopped before the end: no Table II metrics)")
    lines.append(timing_text(result["timing"]))
    lines.append(frames_text(result))
    lines.append(write_figures(run_dir, result, exp, data))
    return "\n".join(lines)


# Table II's metrics side by side, each with its unit (hil/offline/metrics.py)
COMPARED = (("max_overshoot", "m"), ("steady_state_error", "m"), ("sway_peak_to_peak", "deg"),
            ("current_total_variation", "A/s"), ("sway_settling_time", "s"), ("saturation_share", "-"))


def compare(run_dirs: list[Path], out: Path | None = None) -> str:
    """Several runs, labelled A, B, ...: their Table II side by side with the differences to A, and
    their position error, sway and current on the same axes (fig_runs_compared.png in `out`, by
    default A's folder)."""
    runs = {}
    key = []
    for i, d in enumerate(run_dirs):
        result, exp, data = load_run(d)
        label = chr(ord("A") + i) if i < 26 else f"R{i + 1}"
        key.append(f"  {label} = {d}  (case {result['case']}, {result['result']})")
        runs[label] = (result, exp, data, metrics_of(exp, data) if result["complete"] else None)
    names = list(runs)
    width = 14
    lines = ["Table II side by side (differences to A):", *key,
             f"{'metric':<34}" + "".join(f"{n:>{width}}" for n in names) +
             "".join(f"{n + ' - A':>{width}}" for n in names[1:])]
    first = runs[names[0]][3]
    for k, unit in COMPARED:
        vals = [getattr(r[3], k) if r[3] is not None else float("nan") for r in runs.values()]
        ref = getattr(first, k) if first is not None else float("nan")
        lines.append(f"{k + ' [' + unit + ']':<34}" + "".join(f"{v:>{width}.6g}" for v in vals) +
                     "".join(f"{v - ref:>+{width}.3g}" for v in vals[1:]))
    stopped = [n for n, r in runs.items() if r[3] is None]
    if stopped:
        lines.append("no metrics (stopped before the end): " + ", ".join(stopped))
    from hil.offline.figures import figure_compare, have_matplotlib, save_figure
    if have_matplotlib():
        exp0 = runs[names[0]][1]
        tr = exp0.trajectory
        window = exp0.metrics.arrival_window(tr.t_travel, tr.duration)
        stops = {n: (None if r[0]["complete"] else float(r[2]["time"][-1])) for n, r in runs.items()}
        fig = figure_compare({n: r[2] for n, r in runs.items()}, exp0, window, stops)
        lines.append(f"figure: {save_figure(fig, (out or run_dirs[0]) / 'fig_runs_compared.png')}")
    return "\n".join(lines)


def run(args) -> int:
    for d in args.run_dir:
        print(f"report: {d}: recomputing the metrics and drawing the figures ...", file=sys.stderr, flush=True)
        print(report(Path(d)))
    if len(args.run_dir) > 1:
        print()
        print(compare([Path(d) for d in args.run_dir], output_dir(args.out, "--out") if args.out else None))
    return 0
