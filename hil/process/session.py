"""One run of the controller process, wired together: real-time set-up, the bus recording,
signals, the progress display, and the run folder written at the end (complete up to any stop).

Run folder: bus.log (candump, every frame sent and received), timeseries.csv (COLUMNS),
timing.csv (per-cycle wake-up jitter, compute time, command->answer latency), config.toml,
result.json (result, timing figures, frame statistics, events, Table II metrics).

The CSVs and bus.log are written while the run goes by processes of their own (runtime/recording.py:
a kill -9 of this process loses no completed row and no frame); a folder that cannot be written, or a
disk without room for the run, is refused before the drive is touched, and a write that fails mid-run
stops the run safely.
"""
from __future__ import annotations

import json
import math
import os
import signal
import sys
import threading
import time
from pathlib import Path

import can

from controller.errors import ConfigError
from drivers.device import open_devices
from hil.config import ExperimentConfig, to_dict, to_toml
from hil.process.control import ControlProcess, ControlRunConfig
from runtime.realtime import apply_realtime, background_thread, promote_helpers, restore_realtime
from runtime.recording import BusLog, CsvStream, TappedBus
from hil.offline.simulate import metrics_of
from hil.provenance import run_info, wall_clock_of
from runtime.row import COL, COLUMNS, TIMING_COLUMNS
from runtime.telemetry import Telemetry

EXIT_OK, EXIT_INTERNAL, EXIT_CONFIG, EXIT_STOPPED = 0, 1, 2, 3
BYTES_PER_CYCLE = 1200    # timeseries + timing rows and ~4 candump lines, with a margin


def default_run_dir(case: int, root: Path = Path("runs")) -> Path:
    return root / f"{time.strftime('%Y%m%d-%H%M%S')}-case{case}"


RESERVE = "result.json.reserve"     # room kept on the disk for result.json, freed when it is written
RESERVE_BYTES = 1 << 20


def reserve_room(path: Path) -> None:
    """Allocate RESERVE_BYTES at `path` (really allocated: a full disk later still has room for
    result.json once this is removed)."""
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
    try:
        os.posix_fallocate(fd, 0, RESERVE_BYTES)
    except OSError:
        os.write(fd, bytes(RESERVE_BYTES))            # a file system without fallocate
    finally:
        os.close(fd)


def make_run_dir(run_dir: Path, unique: bool, force: bool = False) -> Path:
    """Create the run folder. `unique` (a default name): add -2, -3, ... rather than share a folder.
    An existing non-empty folder given by the user is refused unless `force`."""
    run_dir = Path(run_dir)
    if unique:
        base, n = run_dir, 1
        while True:
            try:
                run_dir.mkdir(parents=True)
                return run_dir
            except FileExistsError:
                n += 1
                run_dir = base.with_name(f"{base.name}-{n}")
            except OSError as exc:
                raise ConfigError(f"run folder {run_dir}: cannot create it ({exc})") from None
    try:
        if run_dir.exists() and any(run_dir.iterdir()) and not force:
            raise ConfigError(f"--run-dir {run_dir}: the folder exists and is not empty; "
                              "choose another or pass --force to overwrite it")
        run_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ConfigError(f"run folder {run_dir}: cannot create it ({exc})") from None
    return run_dir


def check_room(run_dir: Path, cycles: int) -> None:
    """Refuse a folder that cannot be written or a disk without room for the whole recording."""
    need = cycles * BYTES_PER_CYCLE
    try:
        probe = run_dir / ".write-test"
        probe.write_bytes(b"x")
        probe.unlink()
        st = os.statvfs(run_dir)
    except OSError as exc:
        raise ConfigError(f"run folder {run_dir}: not writable ({exc})") from None
    free = st.f_bavail * st.f_frsize
    if free < need:
        raise ConfigError(f"run folder {run_dir}: {free / 1e6:.1f} MB free, the recording needs about "
                          f"{need / 1e6:.1f} MB")


class Progress(threading.Thread):
    """Prints one `progress ...` line every `period` s from the latest cycle (off the cycle)."""

    def __init__(self, proc: ControlProcess, out, period: float = 0.25):
        super().__init__(name="progress", daemon=True)
        self.proc, self.out, self.period = proc, out, period
        self.done = threading.Event()
        self.budget = None
        self.thread = self          # as runtime.realtime.promote_helpers sees a helper

    def line(self) -> str | None:
        p = self.proc
        k = p.k
        if k < 0:
            return None
        r = p.rows[k]
        jit = p.window_max_jitter_us
        p.window_max_jitter_us = 0.0
        return (f"progress t={r[COL['time']]:6.2f} s  x={r[COL['trolley_position']]:.4f} m  "
                f"sway={math.degrees(r[COL['sway_angle']]):+6.3f} deg  i={r[COL['current_cmd']]:+7.3f} A  "
                f"jitter(max)={jit:6.1f} us  overruns={p.overruns}")

    def run(self) -> None:
        budget = self.budget = background_thread()
        while not self.done.wait(self.period):
            budget.check()
            text = self.line()
            if text:
                self.out(text)


class TelemetryObserver:
    """Hands each cycle and event of the loop to the telemetry worker; timing once per period."""

    def __init__(self, tel: Telemetry, proc_ref: list, every: int):
        self.tel, self._proc, self.every = tel, proc_ref, max(1, every)
        self._k0 = 0

    def on_cycle(self, k: int, row: tuple, saturated: bool) -> None:
        if k == 0 and self._proc and self._proc[0].t_cycle0 is not None:    # once: the rows' wall-clock anchor
            self.tel.anchor(time.time() - time.monotonic() + self._proc[0].t_cycle0)
        self.tel.cycle(k, row, saturated)
        if (k + 1) % self.every == 0:
            proc, k0 = self._proc[0], self._k0
            self.tel.timing(lambda: proc.timing_window(k0, k + 1))
            self._k0 = k + 1

    def on_event(self, kind: str, text: str) -> None:
        proc = self._proc[0] if self._proc else None
        self.tel.event(kind, text, state=proc.state if proc else None, cycle=proc.k if proc else None)


def device_totals(dev: dict) -> dict:
    """Frame counts summed over the backends (each backend's own figures stay under "devices")."""
    rejected: dict[str, int] = {}
    out = {"frames_accepted": 0, "frames_lost": 0, "frames_resynced": 0, "foreign_drive_cmds": 0}
    for st in dev.values():
        if not isinstance(st, dict):
            continue
        for k, v in st.get("frames_rejected", {}).items():
            rejected[k] = rejected.get(k, 0) + v
        for k in out:
            out[k] += st.get(k, 0)
    return {**out, "frames_rejected": rejected}


def write_mcap(run_dir: Path) -> str:
    """run.mcap from the finished recording ([recording] mcap = true): after the loop has stopped and the
    drive is disabled, so it costs the control cycle nothing; a failure here loses nothing recorded."""
    try:
        from hil.offline.mcap_export import export_mcap
        path, counts = export_mcap(run_dir)
        return f"mcap: {path} ({sum(counts.values())} messages)"
    except ImportError:
        return "mcap: not written: pip install 'crane-hil[mcap]' (hil export RUN_DIR --mcap makes it later)"
    except Exception as exc:          # the run is over and recorded: report, never fail it
        return f"mcap: not written ({type(exc).__name__}: {exc}); hil export RUN_DIR --mcap makes it later"


def run_control(exp: ExperimentConfig, run: ControlRunConfig, bus: can.BusABC, run_dir: Path,
                out=print, progress: bool = True, channel: str = "can0") -> int:
    """Run one experiment on `bus`; always writes `run_dir` (created by the caller, or here);
    returns the process exit code."""
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    check_room(run_dir, exp.n_steps + 1)
    info = run_info(f"{type(bus).__name__} ({getattr(bus, 'channel_info', '')})", channel)
    info.update(case=run.case, lockstep=run.lockstep)    # how to read the recording, even of a killed run
    try:
        (run_dir / "config.toml").write_text(to_toml(exp), encoding="utf-8")
        (run_dir / "run_info.json").write_text(json.dumps(info, indent=2))
        reserve_room(run_dir / RESERVE)
    except OSError as exc:
        raise ConfigError(f"run folder {run_dir}: cannot write config.toml / run_info.json ({exc})") from None
    try:
        # both writer processes start at once (each imports for a while on a slow machine)
        csvs = CsvStream(run_dir, COLUMNS, TIMING_COLUMNS, exp.n_steps + 1, wait=False)
        log = BusLog(run_dir / exp.recording.bus_log, channel=channel, wait=False)
        csvs.started()
        log.started()
    except OSError as exc:
        raise ConfigError(f"run folder {run_dir}: cannot create the recording ({exc})") from None
    devices = open_devices(TappedBus(bus, log), exp, run.lockstep)
    proc_ref: list = []
    tel = observer = None
    if exp.telemetry.enabled:
        def status() -> dict:
            if not proc_ref:       # the queryable can be asked before the loop exists
                return {"state": "STARTING", "case": run.case, "lockstep": run.lockstep, "cycle": -1,
                        "time": None, "run_dir": str(run_dir)}
            p = proc_ref[0]
            return {"state": p.state, "case": run.case, "lockstep": run.lockstep, "cycle": p.k,
                    "time": p.k * p.period if p.k >= 0 else None, "run_dir": str(run_dir),
                    **({"config": to_dict(exp)} if exp.telemetry.status_includes_config else {})}
        tel = Telemetry(exp.telemetry, "control", exp.telemetry.listen, status, exp.telemetry.key("status"))
        if tel.active:
            out(f"telemetry: Zenoh {exp.telemetry.mode} on {exp.telemetry.listen or exp.telemetry.config_file}, "
                f"keys {exp.telemetry.key('**')}; watch with: hil watch")
        observer = TelemetryObserver(tel, proc_ref, round(exp.telemetry.timing_period_s * exp.control_rate_hz))
    proc = ControlProcess(exp, run, devices, observer=observer)
    proc_ref.append(proc)
    csvs.start(proc, log)

    def on_signal(signum, frame):
        proc.stop_signal = signal.Signals(signum).name

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    rt = None
    shower = Progress(proc, out) if progress else None
    if shower:
        shower.start()
    helpers = [csvs, *([tel.worker] if tel is not None else []), *([shower] if shower else [])]
    if not run.lockstep:
        rt = apply_realtime(exp.realtime)
        promote_helpers(rt, exp.realtime, helpers)
        for line in rt.report:
            out(f"realtime: {line}")
        for w in rt.warnings:
            print(f"warning: {w}", file=sys.stderr, flush=True)
    t0 = time.monotonic()
    try:
        reason = proc.run()
    finally:
        wall = time.monotonic() - t0
        if rt is not None:
            restore_realtime(rt)
        if shower:
            shower.done.set()
        for s, h in old.items():
            signal.signal(s, h)
    complete = reason == "completed"
    data = proc.data()
    csv_stats = csvs.close()
    recording = log.close()
    telemetry = tel.close() if tel is not None else {"active": False, "error": "disabled (telemetry.enabled = false)"}
    dev = devices.stats()
    totals = device_totals(dev)
    timing = proc.timing_summary()
    timing["wall_s"] = round(wall, 3)
    result = {
        "case": run.case, "result": reason, "complete": complete, "cycles": proc.cycles,
        "expected_cycles": exp.n_steps + 1, "timing": timing,
        **totals, "frames_ignored": dev["frames_ignored"], "send_errors": dev["send_errors"],
        "saturated_cycles": proc.saturated, "held_cycles": proc.held_cycles, "bus_tx_dropped": getattr(bus, "tx_dropped", None),
        "recv_errors": dev["recv_errors"], "last_recv_error": dev["last_recv_error"],
        "error_frames": dev["error_frames"], "bus_fault": dev["bus_fault"],
        "devices": {k: v for k, v in dev.items() if isinstance(v, dict)},
        "csv": csv_stats, "bus_log": recording, "telemetry": telemetry,
        "realtime": (rt.report + [h.budget.dropped for h in helpers if h.budget and h.budget.dropped]
                     if rt else ["lockstep: no real-time set-up"]),
        "events": proc.events,
        "run_info": info,
        # timeseries.csv's time 0 on the wall clock (UTC): its rows are at this + time
        "wall_clock_cycle0": wall_clock_of(proc.t_cycle0) if proc.t_cycle0 is not None else None,
        # the events' t = 0 on the wall clock (UTC): the controller's start
        "wall_clock_events_t0": wall_clock_of(proc.t_start),
    }
    if complete:
        m = metrics_of(exp, data)
        result["metrics"] = m.as_dict()
        result["metrics_arrival_window_s"] = list(m.arrival_window)
        result["metrics_notes"] = list(m.notes)
    text = json.dumps(result, indent=2)
    for last_try in (False, True):
        try:
            tmp = run_dir / "result.json.tmp"
            tmp.write_text(text)
            os.replace(tmp, run_dir / "result.json")       # never a half-written result.json
            break
        except OSError as exc:
            if not last_try and (run_dir / RESERVE).exists():
                (run_dir / RESERVE).unlink()              # the disk is full: the room kept for this
                continue
            print(f"error: could not write {run_dir / 'result.json'} ({exc}); the result was:\n{text}",
                  file=sys.stderr, flush=True)
    try:
        (run_dir / RESERVE).unlink(missing_ok=True)
    except OSError:
        pass
    out("control result " + json.dumps({k: result[k] for k in result if k not in ("events", "realtime")}))
    if exp.recording.mcap:
        out(write_mcap(run_dir))
    if proc.stop_signal:
        return 128 + int(signal.Signals[proc.stop_signal])   # the shell's convention: 130 SIGINT, 143 SIGTERM
    if reason.startswith("internal error"):
        return EXIT_INTERNAL
    if reason.startswith("device start-up failed"):
        return EXIT_CONFIG             # the device map does not fit the hardware: fix the TOML
    return EXIT_OK if complete else EXIT_STOPPED
