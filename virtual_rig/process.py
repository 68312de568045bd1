"""`hil rig`: the virtual rig as its own process on the bus (docs/protocol.md).

Wires the pure plant, sensors and drive model to the bus; nothing physical is computed here.
Lockstep mode: the plant advances exactly one control period per valid DRIVE_CMD while the
drive is ENABLED and answers at once (PSD_ANGLE then ENCODER), so runs are deterministic.
Real-time mode: the plant follows the wall clock in fixed steps of the encoder period.
Scenario times (disturbance start) count from the first ENABLE.
"""
from __future__ import annotations

import json
import math
import signal
import statistics
import time
from collections import deque
from dataclasses import dataclass

import can

from controller.errors import require
from drivers.bus import ReceiveErrors
from drivers.protocol_v1.codec import Codec, DriveCmd, FaultCode, PsdStatus, Rejection, RigState
from hil.config import ExperimentConfig
from hil.realtime import apply_realtime, restore_realtime, wait_until
from virtual_rig.drive import DriveModel
from virtual_rig.plant import CranePlant
from virtual_rig.sensors import PsdCamera, encoder_counts


STEP_COST_SAMPLES = 4096


@dataclass(frozen=True)
class RigRunConfig:
    lockstep: bool = False
    status_period_s: float = 0.1          # RIG_STATUS at 10 Hz
    handshake_period_s: float = 0.05      # lockstep: re-send the first measurement until the first DRIVE_CMD
    inject_fault_at: float | None = None  # [s] after the first ENABLE
    duration: float | None = None         # stop by itself after this many seconds [s]

    def __post_init__(self) -> None:
        if self.inject_fault_at is not None:
            require(math.isfinite(self.inject_fault_at) and self.inject_fault_at >= 0, "--inject-fault-at",
                    self.inject_fault_at, "must be a finite time >= 0 s after the first ENABLE")
        if self.duration is not None:
            require(math.isfinite(self.duration) and self.duration > 0, "--duration", self.duration,
                    "must be a finite time > 0 s")


class RigProcess:
    def __init__(self, exp: ExperimentConfig, run: RigRunConfig, bus: can.BusABC):
        self.exp, self.run_cfg, self.bus = exp, run, bus
        self.plant = CranePlant(exp.rig, exp.disturbances)
        self.camera = PsdCamera(exp.psd)
        self.drive = DriveModel(exp.drive, exp.rig.travel_min, exp.rig.travel_max)
        self.codec = Codec(exp.protocol, role="rig")
        self.stop_requested = False
        self.steps = 0
        self.overruns = 0
        # the cost of the last STEP_COST_SAMPLES plant steps only: a long run must not grow (locked) memory
        self.step_cost_ns: deque[int] = deque(maxlen=STEP_COST_SAMPLES)
        self.encoder_frames = 0
        self.send_errors = 0
        self._injected = False
        self._rx = ReceiveErrors(bus)       # recv never raises: errors counted (drivers/bus.py)
        self.t_enable: float | None = None   # wall time of the first ENABLE (real-time)
        self.last_flags: int | None = None    # DriveFlags of the last valid DRIVE_CMD
        self.state_at_exit: str | None = None
        self.realtime_report: list[str] = []
        self._status_sent: tuple | None = None
        self.telemetry = None               # hil.telemetry.Telemetry, set by serve()

    # -- frames out ----------------------------------------------------------
    def _send(self, enc) -> None:
        can_id, data = enc
        try:
            self.bus.send(can.Message(arbitration_id=can_id, data=data, is_extended_id=False), timeout=0.0)
        except (can.CanError, OSError, ValueError):
            self.send_errors += 1

    def _send_psd(self, sample) -> None:
        status = (PsdStatus.VALID if sample.valid else 0) | (PsdStatus.OUT_OF_RANGE if sample.out_of_range else 0)
        self._send(self.codec.encode_psd(sample.angle_urad, int(status)))

    def _send_encoder(self) -> None:
        self._send(self.codec.encode_encoder(encoder_counts(self.exp.encoder, self.plant.state.q),
                                             self.drive.encoder_status, self.drive.echo))
        self.encoder_frames += 1

    def _status_if_changed(self) -> None:
        """RIG_STATUS at once on a state change (the periodic one may be up to 100 ms away)."""
        if (self.drive.state, self.drive.fault_code) != self._status_sent:
            self._send_status()
            if self.telemetry is not None:
                self.telemetry.event("drive_state", RigState(self.drive.state).name,
                                     fault_code=FaultCode(self.drive.fault_code).name, t=self.plant.state.t)

    def _publish_state(self) -> None:
        """The rig's true state (ground truth next to the controller's estimates), off the cycle."""
        if self.telemetry is not None:
            st = self.plant.state
            self.telemetry.rig_state({"t": st.t, "trolley_position": self.plant.trolley_position,
                                      "sway_angle": st.theta, "crank_angle": st.q,
                                      "drive_state": RigState(self.drive.state).name, "current": self.drive.current,
                                      "brake": self.drive.brake,
                                      "fault_code": FaultCode(self.drive.fault_code).name,
                                      "overruns": self.overruns, "plant_steps": self.steps})

    def _send_status(self) -> None:
        self._status_sent = (self.drive.state, self.drive.fault_code)
        self._send(self.codec.encode_rig_status(int(self.drive.state), int(self.drive.fault_code),
                                                self.drive.current, self.codec.stats.rejected_total))

    # -- frames in -----------------------------------------------------------
    def _on_frame(self, msg: can.Message, now: float):
        breaks = self.codec.stats.sequence_breaks      # the rig's codec decodes DRIVE_CMD only
        f = self.codec.decode(msg.arbitration_id, msg.data, msg.is_extended_id, msg.is_remote_frame)
        enabled = self.drive.state == RigState.ENABLED
        if isinstance(f, DriveCmd):
            self.last_flags = f.flags
            self.drive.on_command(f.current_cmd, f.flags, f.counter, now)   # a stop in it applies first
            if self.drive.state == RigState.ENABLED and not enabled and self.t_enable is None:
                self.t_enable = now
                self.plant.state.t = 0.0      # scenario times count from the first ENABLE
        if enabled and self.codec.stats.sequence_breaks != breaks:
            self.drive.fault(FaultCode.COUNTER_CONFLICT)   # two senders on DRIVE_CMD: latched
        if isinstance(f, (DriveCmd, Rejection)):
            return f
        return None

    def _step_plant(self, dt: float) -> None:
        st = self.plant.state
        braked = self.drive.brake
        i = self.drive.output(self.plant.trolley_position, st.at_stop, st.q_dot, dt)
        if self.drive.brake != braked and self.telemetry is not None:
            self.telemetry.event("brake", "engaged" if self.drive.brake else "released",
                                 trolley_position=self.plant.trolley_position, t=st.t)
        t0 = time.perf_counter_ns()
        self.plant.step(i, dt, brake=self.drive.brake)
        self.step_cost_ns.append(time.perf_counter_ns() - t0)
        self.steps += 1
        inj = self.run_cfg.inject_fault_at
        if inj is not None and not self._injected and self.t_enable is not None and self.plant.state.t >= inj:
            self._injected = True             # once: a FAULT_RESET clears it for good
            self.drive.fault(FaultCode.INJECTED)

    # -- loops ---------------------------------------------------------------
    def run(self) -> dict:
        self.camera.update(0.0, self.plant.state.theta)
        self._send_status()
        rt = None if self.run_cfg.lockstep else apply_realtime(self.exp.realtime)
        self.realtime_report = rt.report if rt else []
        t_start = time.monotonic()
        try:
            if self.run_cfg.lockstep:
                self._run_lockstep(t_start)
            else:
                self._run_realtime(t_start)
        finally:
            if rt is not None:
                restore_realtime(rt)
            self.state_at_exit = RigState(self.drive.state).name   # as the controller left it
            self.drive.state = RigState.DISABLED if self.drive.state != RigState.FAULT else self.drive.state
            self.drive.current_cmd = 0.0
        return self.summary(time.monotonic() - t_start)

    def _expired(self, t_start: float, now: float) -> bool:
        d = self.run_cfg.duration
        return self.stop_requested or (d is not None and now - t_start >= d)

    def _run_lockstep(self, t_start: float) -> None:
        dt = self.exp.dt
        started = False
        next_hello = 0.0
        steps_per_status = max(1, round(self.run_cfg.status_period_s / dt))
        while True:
            now = time.monotonic()
            if self._expired(t_start, now):
                return
            if not started and now >= next_hello:     # handshake: the first measurement, until answered
                self._send_psd(self.camera.latest)
                self._send_encoder()
                self._send_status()
                next_hello = now + self.run_cfg.handshake_period_s
            msg = self._rx.recv(0.02)
            if msg is None:
                continue
            f = self._on_frame(msg, time.monotonic())
            if not isinstance(f, DriveCmd):
                continue
            started = True
            new = None
            if self.drive.state == RigState.ENABLED:
                self._step_plant(dt)
                new = self.camera.update(self.plant.state.t, self.plant.state.theta)
            if new is not None:
                self._send_psd(new)
            self._status_if_changed()
            self._send_encoder()
            if self.steps % steps_per_status == 0:
                self._send_status()
                self._publish_state()

    def _run_realtime(self, t_start: float) -> None:
        period = 1.0 / self.exp.encoder.rate_hz
        spin = self.exp.realtime.spin_us * 1e-6
        next_status = t_start
        k = 0
        while True:
            deadline = t_start + k * period
            now = wait_until(deadline, spin)
            if self._expired(t_start, now):
                return
            if now - deadline > period:
                self.overruns += 1
            for _ in range(2000):                       # drain, bounded so a flood cannot stall us
                msg = self._rx.recv(0.0)
                if msg is None:
                    break
                self._on_frame(msg, now)
            self.drive.check_watchdog(now)
            if k > 0 and self.t_enable is not None:
                # at rest until the first ENABLE (as in lockstep): scenario disturbances count from
                # it, and must not push a trolley nobody controls yet
                self._step_plant(period)
            sample = self.camera.update(k * period, self.plant.state.theta)
            if sample is not None:
                self._send_psd(sample)
            self._status_if_changed()
            self._send_encoder()
            if now >= next_status:
                self._send_status()
                self._publish_state()
                next_status += self.run_cfg.status_period_s
            k += 1

    def summary(self, wall: float) -> dict:
        cost = sorted(self.step_cost_ns)
        s = self.codec.stats
        return {
            "mode": "lockstep" if self.run_cfg.lockstep else "realtime",
            "wall_s": round(wall, 3),
            "plant_steps": self.steps,
            "encoder_frames": self.encoder_frames,
            "encoder_rate_hz": round(self.encoder_frames / wall, 2) if wall > 0 else 0.0,
            "overruns": self.overruns,
            "step_cost_us_median": round(statistics.median(cost) / 1000, 2) if cost else None,
            "step_cost_us_p99": round(cost[int(0.99 * (len(cost) - 1))] / 1000, 2) if cost else None,
            "frames_accepted": s.accepted,
            "frames_rejected": dict(s.rejected),
            "frames_lost": s.lost,
            "frames_ignored": s.ignored,
            "send_errors": self.send_errors,
            "bus_tx_dropped": getattr(self.bus, "tx_dropped", None),   # crane_local: copies a stalled peer missed
            "recv_errors": self._rx.count,
            "last_recv_error": self._rx.last,
            "frames_resynced": s.resyncs,
            "stops_out_of_turn": s.stops_out_of_turn,
            "final_state": RigState(self.drive.state).name,
            "state_at_exit": self.state_at_exit,
            "last_command_flags": self.last_flags,
            "realtime": self.realtime_report,
            "fault_code": FaultCode(self.drive.fault_code).name,
        }


def serve(exp: ExperimentConfig, run: RigRunConfig, bus: can.BusABC, out=print) -> dict:
    """Run until SIGINT/SIGTERM (or `duration`), then close the bus and print the summary as one JSON line."""
    rig = RigProcess(exp, run, bus)
    if exp.telemetry.enabled:
        from hil.config import to_dict
        from hil.telemetry import Telemetry

        def status() -> dict:
            return {"state": RigState(rig.drive.state).name, "fault_code": FaultCode(rig.drive.fault_code).name,
                    "mode": "lockstep" if run.lockstep else "realtime", "plant_steps": rig.steps,
                    "t": rig.plant.state.t,
                    **({"config": to_dict(exp)} if exp.telemetry.status_includes_config else {})}
        rig.telemetry = Telemetry(exp.telemetry, "rig", exp.telemetry.rig_listen, status,
                                  exp.telemetry.key("rig", "status"))

    def stop(signum, frame):
        rig.stop_requested = True

    old = {s: signal.signal(s, stop) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        summary = rig.run()
    finally:
        if rig.telemetry is not None:
            tel_stats = rig.telemetry.close()
        for s, h in old.items():
            signal.signal(s, h)
        bus.shutdown()
    if rig.telemetry is not None:
        summary["telemetry"] = tel_stats
    out("rig summary " + json.dumps(summary))
    return summary
