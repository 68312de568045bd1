"""`hil bench`: jitter, latency, step cost and lockstep speed, each against a baseline of the same run."""
from __future__ import annotations

import json
import math
import time
from pathlib import Path

from controller.errors import ConfigError
from drivers.bus import add_bus_options, bus_argv, bus_config_from_args, resolve
from hil.commands.common import output_dir, output_file, rate_hz
from hil.offline.bench import compare, compare_table, run_bench, stages, summary_table


def add_subparser(sub) -> None:
    p = sub.add_parser("bench", help="measure loop jitter, latency, step cost and lockstep speed (docs/performance.md)")
    add_bus_options(p)
    p.add_argument("--seconds", type=float, default=60.0, help="length of each jitter run [s] (default 60)")
    p.add_argument("--rates", default="1000,2000", help="control rates [Hz], comma-separated (default 1000,2000)")
    p.add_argument("--json", default="runs/bench.json", help="where the figures are written (default runs/bench.json)")
    p.add_argument("--compare", metavar="BASELINE.json",
                   help="compare the figures with a stored bench (docs/bench-results.json: this machine's) and exit 4 "
                        "if one is worse by more than --threshold")
    p.add_argument("--threshold", type=float, default=1.5,
                   help="with --compare: the factor a figure may be worse by (default 1.5; the host is noisy)")
    p.add_argument("--from", dest="from_json", metavar="RESULT.json",
                   help="with --compare: compare this recorded bench instead of running one")
    p.set_defaults(func=run)


def _load(path: str, flag: str) -> dict:
    try:
        return json.loads(Path(path).read_text())
    except OSError as e:
        raise ConfigError(f"{flag} {path}: cannot read it ({e.strerror})") from None
    except ValueError as e:
        raise ConfigError(f"{flag} {path}: not a bench JSON ({e})") from None


def run(args) -> int:
    if args.from_json and not args.compare:
        raise ConfigError("--from RESULT.json needs --compare BASELINE.json")
    if not (math.isfinite(args.threshold) and args.threshold >= 1.0):
        raise ConfigError(f"--threshold {args.threshold}: must be a factor >= 1")
    baseline = _load(args.compare, "--compare") if args.compare else None
    if args.from_json:
        return _report(baseline, _load(args.from_json, "--from"), args.threshold)
    try:
        rates = [rate_hz(x) for x in args.rates.split(",")]
    except ValueError:
        raise ConfigError(f"--rates {args.rates!r}: expected rates in [100, 10000] Hz separated by commas") from None
    if not 6.0 <= args.seconds <= 3600.0:       # also false for NaN
        raise ConfigError(f"--seconds {args.seconds}: must be in [6, 3600] (the controller's run covers the travel phase)")
    kw = resolve(bus_config_from_args(args))
    path = Path(args.json)
    output_dir(str(path.parent), "--json")
    output_file(args.json, "--json")
    progress = Progress(stages(args.seconds, rates))
    try:
        res = run_bench(bus_argv(kw), kw, args.seconds, rates, out=progress.stage)
    finally:
        progress.close()
    path.write_text(json.dumps(res, indent=2))
    print(summary_table(res))
    print(f"all figures: {path}")
    return _report(baseline, res, args.threshold) if baseline is not None else 0


def _report(baseline: dict, res: dict, threshold: float) -> int:
    rows = compare(baseline, res, threshold)
    print(compare_table(rows, threshold, baseline))
    return 4 if any(r.regressed for r in rows) else 0


class Progress:
    """One progress bar over the whole bench, in expected seconds, the current stage as its label.
    tqdm: a small pure-Python package that draws a bar with an ETA on a terminal and falls back to
    plain periodic lines in a log; rich would bring a whole console library for one bar. Without
    tqdm installed, each stage is one printed line."""

    def __init__(self, plan: list[tuple[str, float]]):
        self.plan, self.i, self.t = dict(plan), 0, time.monotonic()
        self._done = 0.0
        self._current: str | None = None
        try:
            from tqdm import tqdm
            self.bar = tqdm(total=round(sum(self.plan.values())), unit="s", desc="hil bench", dynamic_ncols=True,
                            bar_format="{desc}: {percentage:3.0f}%|{bar}| {elapsed}<{remaining}")
        except ImportError:
            self.bar = None

    def _finish_current(self) -> None:
        if self._current is not None and self.bar is not None:
            step = self.plan[self._current]
            self.bar.update(round(self._done + step) - round(self._done))
            self._done += step

    def stage(self, name: str) -> None:
        self._finish_current()
        self._current = name
        if self.bar is None:
            print(f"{name} ...", flush=True)
        else:
            self.bar.set_description_str(name)

    def close(self) -> None:
        self._finish_current()
        self._current = None
        if self.bar is not None:
            self.bar.close()
