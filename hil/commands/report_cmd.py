"""`hil report RUN_DIR`: the metrics and timing of a recorded run, and its plots written again."""
from __future__ import annotations

import json
from pathlib import Path

from controller.errors import ConfigError
from hil.config import load_config
from hil.offline.figures import write_case_figures, write_overlay
from hil.offline.report import frames_text, read_csv, table_ii, timing_text
from hil.offline.simulate import metrics_of, run_offline


def add_subparser(sub) -> None:
    p = sub.add_parser("report", help="metrics, timing and plots of a recorded run folder")
    p.add_argument("run_dir", nargs="+", help="run folder(s) written by `hil control` or `hil demo`; with several, "
                   "also their Table II side by side and one overlay figure")
    p.set_defaults(func=run)


def write_figures(run_dir: Path, result: dict, exp, data) -> str:
    """Figs. 8-13 of the run, and the run over the offline simulator of the same case and configuration."""
    if not len(data["time"]):
        return "figures: none (no data recorded)"
    case, tr = result["case"], exp.trajectory
    window = exp.metrics.arrival_window(tr.t_travel, tr.duration)
    stop = None if result["complete"] else float(data["time"][-1])
    pngs = write_case_figures(run_dir, {case: data}, exp, window, {case: stop})
    if not pngs:
        return "figures: skipped (pip install 'crane-hil[plot]' for matplotlib)"
    kind = "lockstep" if result["timing"].get("mode") == "lockstep" else "real time"
    ov = write_overlay(run_dir / "fig_overlay.png", case, data, run_offline(exp, case).data,
                       (f"{kind} over the bus", "offline simulator"), window, stop)
    return "figures: " + ", ".join(str(p) for p in [*pngs, ov])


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


def compare(run_dirs: list[Path]) -> str:
    """Several runs: their Table II side by side with the differences to the first, and their
    position error, sway and current on the same axes (fig_runs_compared.png in the first run's folder)."""
    runs = {}
    for d in run_dirs:
        result, exp, data = load_run(d)
        label = f"{d.name} (case {result['case']})"
        while label in runs:
            label += "'"
        runs[label] = (result, exp, data, metrics_of(exp, data) if result["complete"] else None)
    names = list(runs)
    keys = ("max_overshoot", "steady_state_error", "sway_peak_to_peak", "current_total_variation",
            "sway_settling_time", "saturation_share")
    width = max(22, *(len(n) for n in names))
    lines = ["Table II side by side (differences to the first run):",
             f"{'metric':<26}" + "".join(f"{n:>{width}}" for n in names) +
             "".join(f"{'- ' + n.split()[0]:>{width}}" for n in names[1:])]
    first = runs[names[0]][3]
    for k in keys:
        vals = [getattr(r[3], k) if r[3] is not None else float("nan") for r in runs.values()]
        ref = getattr(first, k) if first is not None else float("nan")
        lines.append(f"{k:<26}" + "".join(f"{v:>{width}.6g}" for v in vals) +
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
        lines.append(f"figure: {save_figure(fig, run_dirs[0] / 'fig_runs_compared.png')}")
    return "\n".join(lines)


def run(args) -> int:
    for d in args.run_dir:
        print(report(Path(d)))
    if len(args.run_dir) > 1:
        print()
        print(compare([Path(d) for d in args.run_dir]))
    return 0
