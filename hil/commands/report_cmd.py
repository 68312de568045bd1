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
    p.add_argument("run_dir", nargs="+", help="run folder(s) written by `hil control` or `hil demo`")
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


def report(run_dir: Path) -> str:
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
    lines = [f"{run_dir}: case {result['case']}, {result['result']}, {len(data['time'])} cycles"]
    if result["complete"]:
        lines.append(table_ii({result["case"]: metrics_of(exp, data)}))   # recomputed from the recording
    else:
        lines.append("  (stopped before the end: no Table II metrics)")
    lines.append(timing_text(result["timing"]))
    lines.append(frames_text(result))
    lines.append(write_figures(run_dir, result, exp, data))
    return "\n".join(lines)


def run(args) -> int:
    for d in args.run_dir:
        print(report(Path(d)))
    return 0
