"""`hil control --lockstep`: the controller process, closing the loop with the rig only through CAN.

Each cycle: wait for the ENCODER that echoes the last DRIVE_CMD (lockstep) -> update drivers ->
safety checks -> controller step -> send DRIVE_CMD. The same controller object as the offline
simulator; the drive is left disabled on every exit path.
(The real-time cyclic executive is the next step of issue 4.)
"""
from __future__ import annotations

import json
import signal
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from controller.base import Measurement
from controller.cases import make_controller
from controller.trajectory import Trajectory
from drivers.devices import Encoder, RigLink
from drivers.protocol import DriveFlags, EncoderFrame
from hil.config import ExperimentConfig, to_toml
from hil.report import write_csv
from hil.simulate import COLUMNS, metrics_of


@dataclass(frozen=True)
class ControlRunConfig:
    case: int = 5
    lockstep: bool = True
    sensor_timeout_s: float = 5.0        # lockstep: no echo within this -> stop (real rigs: 5 periods)
    first_contact_timeout_s: float = 60.0
    run_dir: Path | None = None


class StopRun(Exception):
    def __init__(self, reason: str):
        super().__init__(reason)
        self.reason = reason


class ControlProcess:
    def __init__(self, exp: ExperimentConfig, run: ControlRunConfig, link: RigLink):
        self.exp, self.run_cfg, self.link = exp, run, link
        n = exp.controller.nominal
        link.encoder = Encoder(n.counts_per_rev, n.gear_ratio, link.encoder.linkage)
        self.ctrl = make_controller(run.case, exp.controller)
        self.traj = Trajectory(exp.trajectory, n)
        self.stop_requested = False
        self.cycle = 0

    def _wait_echo(self, counter: int) -> EncoderFrame:
        end = time.monotonic() + self.run_cfg.sensor_timeout_s
        while True:
            if self.stop_requested:
                raise StopRun("stopped by signal")
            now = time.monotonic()
            if now > end:
                raise StopRun(f"encoder silent: no ENCODER echo of DRIVE_CMD {counter} "
                              f"within {self.run_cfg.sensor_timeout_s} s")
            msg = self.link.bus.recv(min(0.05, end - now))
            if msg is None:
                continue
            f = self.link.handle(msg, time.monotonic())
            if isinstance(f, EncoderFrame) and f.echo == counter:
                if f.status & 0x02:
                    raise StopRun("rig reports FAULT")
                return f

    def run(self) -> tuple[dict, str]:
        exp = self.exp
        dt, n = exp.dt, exp.n_steps
        rows = np.full((n + 1, len(COLUMNS)), np.nan)
        reason = "completed"
        link = self.link
        end = time.monotonic() + self.run_cfg.first_contact_timeout_s
        while link.encoder.last is None or link.psd.last is None:
            if time.monotonic() > end or self.stop_requested:
                reason = "no sensor frames from the rig"
                break
            link.poll(time.monotonic(), timeout=0.05)
        k = 0
        try:
            if reason != "completed":
                raise StopRun(reason)
            for k in range(n + 1):
                m = Measurement(link.encoder.counts, link.psd.sway_angle)
                ref = self.traj.sample(k * dt)
                out = self.ctrl.step(m, ref, dt)
                rows[k] = (k * dt, out.trolley_position, ref.position, out.position_error, out.trolley_velocity,
                           out.sway_angle, ref.sway, out.sliding, out.disturbance_estimate, out.accel_ref,
                           out.current_cmd)
                counter = link.drive.command(out.current_cmd, int(DriveFlags.ENABLE), k)
                self._wait_echo(counter)
        except StopRun as stop:
            reason = stop.reason
            rows = rows[:k]  # complete up to the stop
        finally:
            self._disable()
        data = {c: rows[:, j] for j, c in enumerate(COLUMNS)}
        return data, reason

    def _disable(self) -> None:
        """QUICK_STOP then plain disable, zero current: sent on every exit path."""
        link = self.link
        for flags in (int(DriveFlags.QUICK_STOP), 0):
            link.drive.command(0.0, flags, 0xFFFF)
            time.sleep(0.002)


def run_control(exp: ExperimentConfig, run: ControlRunConfig, link: RigLink, out=print) -> int:
    proc = ControlProcess(exp, run, link)

    def stop(signum, frame):
        proc.stop_requested = True

    old = {s: signal.signal(s, stop) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        data, reason = proc.run()
    finally:
        for s, h in old.items():
            signal.signal(s, h)
    complete = reason == "completed"
    result = {"case": run.case, "result": reason, "cycles": int(len(data["time"])),
              "frames_rejected": dict(link.codec.stats.rejected), "frames_lost": link.codec.stats.lost}
    if complete:
        result["metrics"] = metrics_of(exp, data).as_dict()
    if run.run_dir is not None:
        d = Path(run.run_dir)
        d.mkdir(parents=True, exist_ok=True)
        write_csv(d / "timeseries.csv", data)
        (d / "config.toml").write_text(to_toml(exp))
        (d / "result.json").write_text(json.dumps(result, indent=2))
    out("control result " + json.dumps(result))
    return 0 if complete else 3
