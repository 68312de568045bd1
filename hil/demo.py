"""`hil demo`: the virtual rig and the controller as two processes on one bus, in real time.

For each case: start `hil rig` (a fresh rig, trolley at the start position), start `hil control`,
show its progress on one line, collect its result. Both processes are always cleaned up: on
Ctrl-C (the controller disables the drive and writes its recording first), and when either dies.
"""
from __future__ import annotations

import json
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

from controller.errors import HilError
from drivers.bus import bus_argv, describe
from hil.config import ExperimentConfig, to_toml
from hil.offline.metrics import Metrics
from hil.offline.figures import write_case_figures
from hil.offline.report import read_csv, table_ii, timing_text


class Child:
    def __init__(self, argv: list[str], name: str):
        self.name = name
        self.p = subprocess.Popen([sys.executable, "-m", "hil.cli", *argv], stdout=subprocess.PIPE,
                                  stderr=subprocess.STDOUT, text=True, bufsize=1)
        self.lines: list[str] = []
        self._t = threading.Thread(target=self._read, daemon=True)
        self._t.start()

    def _read(self) -> None:
        for line in self.p.stdout:
            self.lines.append(line.rstrip("\n"))

    def alive(self) -> bool:
        return self.p.poll() is None

    def stop(self, sig=signal.SIGTERM, timeout: float = 10.0) -> None:
        if self.alive():
            self.p.send_signal(sig)
            try:
                self.p.wait(timeout)
            except subprocess.TimeoutExpired:
                self.p.kill()
                self.p.wait()
        self._t.join(5)


class Demo:
    def __init__(self, exp: ExperimentConfig, bus_kw: dict, root: Path, out=print, live: bool | None = None,
                 rig_watchdog_ms: float = 100.0):
        self.exp, self.bus_kw, self.root, self.out = exp, bus_kw, root, out
        self.rig_watchdog_ms = rig_watchdog_ms
        self.live = sys.stdout.isatty() if live is None else live
        self.children: list[Child] = []
        self._last_sec = -1

    def _progress(self, line: str) -> None:
        text = line[len("progress "):]
        if self.live:
            sys.stdout.write("\r  " + text + "  ")
            sys.stdout.flush()
            return
        sec = int(float(text.split("t=")[1].split()[0]))
        if sec != self._last_sec:          # not a terminal: about one line per simulated second
            self._last_sec = sec
            self.out("  " + text)

    def run_case(self, case: int, cfg_path: Path) -> dict:
        bus = bus_argv(self.bus_kw)
        run_dir = self.root / f"case{case}"
        rig = Child(["rig", *bus, "--config", str(cfg_path), "--watchdog-ms", str(self.rig_watchdog_ms)], "rig")
        self.children.append(rig)
        ctl = Child(["control", *bus, "--config", str(cfg_path), "--case", str(case), "--run-dir", str(run_dir)],
                    "control")
        self.children.append(ctl)
        self.out(f"  rig pid {rig.p.pid}, control pid {ctl.p.pid}")
        seen = 0
        result = None
        while True:
            lines = ctl.lines
            for line in lines[seen:]:
                if line.startswith("progress "):
                    self._progress(line)
                elif line.startswith("control result "):
                    result = json.loads(line[len("control result "):])
                elif line.startswith(("warning", "error", "Traceback")) or (
                        line.startswith("realtime: ") and "skipped" in line):
                    self.out(("\n" if self.live else "") + "  control: " + line)
            seen = len(lines)
            if not ctl.alive() and not ctl._t.is_alive():
                break
            if not rig.alive():
                # the controller notices the silence itself and stops safely; give it that chance
                try:
                    ctl.p.wait(5.0)
                except subprocess.TimeoutExpired:
                    ctl.stop()
            time.sleep(0.05)
        if self.live:
            sys.stdout.write("\n")
        rig.stop()
        ctl.stop()
        if result is None:
            tail = "\n".join(ctl.lines[-15:])
            raise HilError(f"case {case}: the controller ended without a result (exit {ctl.p.returncode}):\n{tail}")
        result["run_dir"] = str(run_dir)
        result["exit_code"] = ctl.p.returncode
        return result

    def run(self, cases: list[int]) -> int:
        self.root.mkdir(parents=True, exist_ok=True)
        cfg_path = self.root / "demo.toml"
        cfg_path.write_text(to_toml(self.exp), encoding="utf-8")
        self.out(f"demo: virtual rig + controller on {describe(self.bus_kw)}, cases {cases}, "
                 f"{self.exp.trajectory.duration:g} s each in real time at {self.exp.control_rate_hz:g} Hz")
        self.out(f"demo: sensor timeout {self.exp.safety.sensor_timeout_periods:g} control periods, "
                 f"virtual drive watchdog {self.rig_watchdog_ms:g} ms; "
                 f"run folder {self.root}")
        tel = self.exp.telemetry
        if tel.enabled:
            self.out(f"demo: live telemetry on Zenoh ({tel.listen}, {tel.rig_listen}); watch it from another "
                     f"terminal with:  hil watch" + ("" if tel.rig_name == "crane1" else f" --rig-name {tel.rig_name}"))
        results: dict[int, dict] = {}
        caught: list[int] = []

        def interrupt(signum, frame):
            # explicit, not Python's default: a demo started where SIGINT is ignored (a background job of
            # a script) must still stop on it, and SIGTERM must stop the children too, not orphan them
            caught.append(signum)
            raise KeyboardInterrupt

        old = {sig: signal.signal(sig, interrupt) for sig in (signal.SIGINT, signal.SIGTERM)}
        try:
            for case in cases:
                self.out(f"case {case}:")
                results[case] = self.run_case(case, cfg_path)
                r = results[case]
                if not r["complete"]:
                    self.out(f"  case {case} STOPPED: {r['result']}")
        except KeyboardInterrupt:
            self.out("\ndemo: interrupted; stopping the controller (drive disabled) and the rig")
            return 128 + (caught[0] if caught else signal.SIGINT)     # 130 SIGINT, 143 SIGTERM
        finally:
            signal.signal(signal.SIGINT, signal.SIG_IGN)      # the children's stop is not interrupted in turn
            signal.signal(signal.SIGTERM, signal.SIG_IGN)
            for c in self.children:        # the controller first: it disables the drive
                if c.name == "control":
                    c.stop(signal.SIGINT)
            for c in self.children:
                c.stop()
            for sig, h in old.items():
                signal.signal(sig, h)
        self._summary(results)
        return 0 if results and all(r["complete"] for r in results.values()) else 3

    def _summary(self, results: dict[int, dict]) -> None:
        done = {c: r for c, r in results.items() if r["complete"]}
        if done:
            self.out("\nTable II over the bus in real time (sim) next to the paper's published values (paper):")
            self.out(table_ii({c: Metrics(**r["metrics"], arrival_window=tuple(r.get("metrics_arrival_window_s") or
                                                                               (float("nan"),) * 2),
                                          notes=tuple(r.get("metrics_notes") or ())) for c, r in done.items()}))
        for c, r in results.items():
            self.out(f"\ncase {c}: {r['result']}; " + timing_text(r["timing"]))
        data = {c: read_csv(Path(r["run_dir"]) / "timeseries.csv") for c, r in done.items()}
        tr = self.exp.trajectory
        pngs = write_case_figures(self.root, data, self.exp, self.exp.metrics.arrival_window(tr.t_travel, tr.duration))
        self.out(f"\nrun folder: {self.root}  (per case: bus.log, timeseries.csv, timing.csv, result.json)"
                 + (f"\nfigures: {', '.join(p.name for p in pngs)}" if pngs else ""))
        self.out(f"again from the recording: hil report {self.root}/case*")
