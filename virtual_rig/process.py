"""`hil rig`: the virtual rig as its own process on the bus (docs/protocol.md).

Wires the pure plant, sensors and drive model to the bus through the nodes `[device]` names
(virtual_rig/nodes.py: protocol v1, or a CiA 402 drive and a DBC-described PSD camera); nothing
physical is computed here.
Lockstep mode: the plant advances exactly one control period per drive command (per SYNC where
[device.sync] is on) while the drive stays ENABLED (or a CiA 402 drive's stop ramp runs), and
answers at once (the sway sensor's frame, then the drive's), so runs are deterministic.
Real-time mode: the plant follows the wall clock in fixed steps of the encoder period (with SYNC,
up to each SYNC's arrival too). Scenario times (disturbance start) count from the first ENABLE.
"""
from __future__ import annotations

import dataclasses
import json
import math
import signal
import statistics
import sys
import time
from collections import deque
from dataclasses import dataclass

import can

from controller.errors import require
from drivers.bus import ReceiveErrors
from drivers.protocol_v1.codec import FaultCode, RigState
from runtime.realtime import apply_realtime, demote, promote_helpers, restore_realtime, wait_until
from virtual_rig.config import RigProcessConfig
from virtual_rig.drive import DriveModel
from virtual_rig.plant import CranePlant
from virtual_rig.nodes import make_nodes
from virtual_rig.sensors import PsdCamera


STEP_COST_SAMPLES = 4096
# this far behind its clock the rig cannot keep real time here (an emulating VM): it leaves SCHED_FIFO
BEHIND_S = 0.2


@dataclass(frozen=True)
class RigRunConfig:
    lockstep: bool = False
    status_period_s: float = 0.1          # RIG_STATUS at 10 Hz
    handshake_period_s: float = 0.05      # lockstep: re-send the first measurement until the first DRIVE_CMD
    inject_fault_at: float | None = None  # [s] after the first ENABLE
    inject_fault: str = "drive"           # "drive": a latched INJECTED fault; "heartbeat": a CiA 402 node falls silent
    duration: float | None = None         # stop by itself after this many seconds [s]

    def __post_init__(self) -> None:
        if self.inject_fault_at is not None:
            require(math.isfinite(self.inject_fault_at) and self.inject_fault_at >= 0, "--inject-fault-at",
                    self.inject_fault_at, "must be a finite time >= 0 s after the first ENABLE")
        require(self.inject_fault in ("drive", "heartbeat"), "--inject-fault", self.inject_fault,
                "must be drive or heartbeat")
        if self.duration is not None:
            require(math.isfinite(self.duration) and self.duration > 0, "--duration", self.duration,
                    "must be a finite time > 0 s")


class RigProcess:
    def __init__(self, exp: RigProcessConfig, run: RigRunConfig, bus: can.BusABC):
        self.exp, self.run_cfg, self.bus = exp, run, bus
        self.plant = CranePlant(exp.rig, exp.disturbances)
        self.camera = PsdCamera(exp.psd)
        self.drive = DriveModel(exp.drive, exp.rig.travel_min, exp.rig.travel_max)
        self.sync_on = exp.device.sync.enabled
        self.sync_id = exp.device.sync.cob_id
        self.stop_requested = False
        self.steps = 0
        self.ramp_steps = 0                 # lockstep: plant steps of a CiA 402 stop ramp (after the run)
        self.overruns = 0
        self.max_late_s = 0.0                     # real time: the rig's longest wake-up lateness [s]
        self.max_late_at_s = None                 # and when [s from the rig's start]
        self.syncs = 0
        # the cost of the last STEP_COST_SAMPLES plant steps only: a long run must not grow (locked) memory
        self.step_cost_ns: deque[int] = deque(maxlen=STEP_COST_SAMPLES)
        self.encoder_frames = 0
        self.send_errors = 0
        self.frames_ignored = 0
        self._injected = False
        self.heartbeat_lost = False         # injected: emulated CANopen nodes stop their heartbeat
        self._rx = ReceiveErrors(bus)       # recv never raises: errors counted (drivers/bus.py)
        self.t_enable: float | None = None   # wall time of the first ENABLE (real-time)
        self.last_flags: int | None = None    # DriveFlags of the last command applied
        self.state_at_exit: str | None = None
        self.realtime_report: list[str] = []
        self._rt = None                     # the real-time set-up, while the run has one
        self.telemetry = None               # runtime.telemetry.Telemetry, set by serve()
        self.nodes = make_nodes(self)       # what [device] names: the rig emulates it
        # real time with SYNC, after a stall: the plant's step [s], so each camera sample gets its own
        self._period = min(1.0 / self.exp.encoder.rate_hz, 1.0 / self.exp.psd.rate_hz)
        self._route = {i: n for n in self.nodes for i in n.rx_ids}
        self._drive_state_seen = (self.drive.state, self.drive.fault_code)   # events on changes only
        self._t_plant: float | None = None  # sync mode, real time: wall time the plant has been advanced to

    # -- frames out ----------------------------------------------------------
    def send(self, can_id: int, data: bytes, extended: bool = False) -> None:
        try:
            self.bus.send(can.Message(arbitration_id=can_id, data=data, is_extended_id=extended), timeout=0.0)
        except (can.CanError, OSError, ValueError):
            self.send_errors += 1

    def _publish(self, sample, on_sync: bool) -> None:
        for n in self.nodes:
            n.publish(sample, on_sync)

    def _status_if_changed(self) -> None:
        """Status at once on a drive state change (the periodic one may be up to 100 ms away)."""
        for n in self.nodes:
            n.status_if_changed()
        seen = (self.drive.state, self.drive.fault_code)
        if seen != self._drive_state_seen:
            self._drive_state_seen = seen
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

    # -- frames in -----------------------------------------------------------
    def apply(self, command) -> None:
        """Run `command` (a call on the drive model); scenario times count from the first ENABLE."""
        enabled = self.drive.state == RigState.ENABLED
        command()
        if self.drive.state == RigState.ENABLED and not enabled and self.t_enable is None:
            self.t_enable = time.monotonic()
            self.plant.state.t = 0.0

    def _on_frame(self, msg: can.Message, now: float) -> str | None:
        """"sync", "command" (a drive command applied now) or None."""
        if msg.is_error_frame:
            return None
        if self.sync_on and msg.arbitration_id == self.sync_id and not msg.is_extended_id:
            self.syncs += 1
            return "sync"
        node = self._route.get(msg.arbitration_id)
        if node is None:
            self.frames_ignored += 1
            return None
        return "command" if node.on_frame(msg, now) else None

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
            if self.run_cfg.inject_fault == "heartbeat":
                self.heartbeat_lost = True
            else:
                self.drive.fault(FaultCode.INJECTED)

    def _periodic(self, now: float) -> None:
        for n in self.nodes:
            n.periodic(now)

    # -- loops ---------------------------------------------------------------
    def run(self) -> dict:
        self.camera.prime(self.plant.state.theta)
        self.camera.update(0.0, self.plant.state.theta)
        self._periodic(time.monotonic())
        rt_cfg = dataclasses.replace(self.exp.realtime, sched_priority=self.exp.realtime.rig_sched_priority)
        rt = None if self.run_cfg.lockstep else apply_realtime(rt_cfg)
        if rt is not None and self.telemetry is not None:
            promote_helpers(rt, rt_cfg, [self.telemetry.worker])
        self._rt = rt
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

    def _lockstep_step(self, was_enabled: bool) -> None:
        """One control period: the plant advances only while the drive was ENABLED before and after
        the command (the enabling commands themselves do not step), then the answer goes out."""
        new = None
        d = self.drive
        ramping = d.reaction == "ramp" and not d.ramp_done      # a CiA 402 stop ramp runs on SYNCs too
        if (was_enabled and d.state == RigState.ENABLED) or ramping:
            self.ramp_steps += not (was_enabled and d.state == RigState.ENABLED)
            self._step_plant(self.exp.dt)
            new = self.camera.update(self.plant.state.t, self.plant.state.theta)
        self._status_if_changed()
        self._publish(new if not self.sync_on else (new or self.camera.latest), self.sync_on)

    def _run_lockstep(self, t_start: float) -> None:
        started = False
        next_hello = 0.0
        steps_per_status = max(1, round(self.run_cfg.status_period_s / self.exp.dt))
        was_enabled = False
        while True:
            now = time.monotonic()
            if self._expired(t_start, now):
                return
            if not started and not self.sync_on and now >= next_hello:   # handshake: the first measurement
                for n in self.nodes:
                    n.handshake()
                next_hello = now + self.run_cfg.handshake_period_s
            self._periodic(now)
            msg = self._rx.recv(0.02)
            if msg is None:
                continue
            if not self.sync_on:
                was_enabled = self.drive.state == RigState.ENABLED
            ev = self._on_frame(msg, time.monotonic())
            if ev == "sync":
                started = True
                was_enabled = self.drive.state == RigState.ENABLED
                for n in self.nodes:
                    n.on_sync(now)
                self._lockstep_step(was_enabled)
            elif ev == "command" and not self.sync_on:
                started = True
                self._lockstep_step(was_enabled)
            else:
                continue
            if self.steps % steps_per_status == 0:
                self._publish_state()

    def _run_realtime(self, t_start: float) -> None:
        """The plant follows the wall clock in steps of the encoder period. With SYNC, a SYNC also
        advances the plant to its arrival, applies the command received before it and samples, so
        the controller's sample is never older than the SYNC that asked for it."""
        period = 1.0 / self.exp.encoder.rate_hz
        spin = self.exp.realtime.spin_us * 1e-6
        next_status = t_start
        k = 0
        self._t_plant = t_start
        while True:
            deadline = t_start + k * period
            if self.sync_on:
                # wait in recv, not in sleep: a SYNC is answered when it arrives, whatever the phase
                # between this clock and the controller's
                now = time.monotonic()
                while now < deadline:
                    msg = self._rx.recv(deadline - now)
                    now = time.monotonic()
                    if msg is not None:
                        self._take(msg, now)
            else:
                now = wait_until(deadline, spin)
            if self._expired(t_start, now):
                return
            if now - deadline > self.max_late_s:       # where the host held the rig up most
                self.max_late_s, self.max_late_at_s = now - deadline, now - t_start
            if now - deadline > period:
                self.overruns += 1
                if now - deadline > BEHIND_S and self._rt is not None and \
                        demote(self._rt, f"the rig ran {(now - deadline) * 1e3:.0f} ms behind its clock"):
                    print(f"warning: {self._rt.warnings[-1]}", file=sys.stderr, flush=True)
            self._drain(period)
            self.drive.check_watchdog(now)
            if self.sync_on:
                self._advance_to(now)
                sample = None
            else:
                if k > 0 and self.t_enable is not None:
                    # at rest until the first ENABLE (as in lockstep): scenario disturbances count from
                    # it, and must not push a trolley nobody controls yet
                    self._step_plant(period)
                sample = self.camera.update(k * period, self.plant.state.theta)
            self._status_if_changed()
            if not self.sync_on:
                self._publish(sample, False)
            self._periodic(now)
            if now >= next_status:
                self._publish_state()
                next_status += self.run_cfg.status_period_s
            k += 1

    def _drain(self, period: float) -> None:
        """The frames that came meanwhile, bounded so a flood cannot stall the loop. The nodes' own
        timers (heartbeat, a camera on its own clock) run on through a backlog, as a real device's
        do: a rig behind its clock answered every SYNC but sent its heartbeat once in 2 s."""
        t_timers = time.monotonic()
        for _ in range(2000):
            msg = self._rx.recv(0.0)
            if msg is None:
                break
            t = time.monotonic()
            self._take(msg, t)
            if t - t_timers >= period:
                self._periodic(t)
                t_timers = t

    def _take(self, msg: can.Message, t: float) -> None:
        """Real time: one received frame; a SYNC advances the plant to the time it came (the bus's
        timestamp), applies the pending command and samples at once."""
        if self._on_frame(msg, t) == "sync":
            self._advance_to(self.arrival(msg, t))     # the nodes' own clocks stay on t: never backwards
            for n in self.nodes:
                n.on_sync(t)
            self._status_if_changed()
            self._publish(self.camera.latest, True)

    def arrival(self, msg: can.Message, t: float) -> float:
        """When the frame came, on the monotonic clock: its bus timestamp (the kernel's, on SocketCAN,
        udp_multicast and crane_local) rather than when this process got to it. A rig held up for
        10 ms that then answers the SYNCs queued meanwhile samples the plant at each SYNC, as a drive
        does, not 10 ms later: the controller would see the trolley jump (a false plausibility stop
        seen at load 4). Never before the plant's last step, never after `t`. (In lockstep the plant has
        no wall time: `_t_plant` is None there.)"""
        ts = msg.timestamp
        if not ts or ts != ts:
            return t
        came = ts - (time.time() - time.monotonic())     # bus timestamps are on the wall clock
        if not 0.0 < t - came <= 1.0:
            return t
        return came if self._t_plant is None else max(self._t_plant, came)

    def _advance_to(self, t: float) -> None:
        """Sync mode: integrate the plant up to wall time `t` (at rest before the first ENABLE) and
        let the camera sample on its own clock."""
        t0 = self._t_plant
        dt = t - t0
        if dt <= 0:
            return
        self._t_plant = t
        if self.t_enable is None:
            self.camera.update(0.0, self.plant.state.theta)
            self._advanced(t, None)
            return
        # In pieces of at most one encoder period, each sampled: a sensor on its own clock has sent a
        # frame every period meanwhile, whatever held this process up, and its frames must show the
        # load's motion one period at a time (one frame carrying 50 ms of motion is a false
        # plausibility stop, seen under load). A stalled rig does not leap: at most 50 ms at once.
        total = min(dt, 0.05)
        n = max(1, math.ceil(total / self._period - 1e-6))
        for j in range(1, n + 1):
            self._step_plant(total / n)
            self._advanced(t0 + dt * j / n, self.camera.update(self.plant.state.t, self.plant.state.theta))

    def _advanced(self, t: float, psd_sample) -> None:
        for node in self.nodes:
            node.advanced(t, psd_sample)

    def summary(self, wall: float) -> dict:
        cost = sorted(self.step_cost_ns)
        out = {
            "mode": "lockstep" if self.run_cfg.lockstep else "realtime",
            "sync": self.sync_on, "syncs": self.syncs,
            "wall_s": round(wall, 3),
            "plant_steps": self.steps, "ramp_steps": self.ramp_steps,
            "encoder_frames": self.encoder_frames,
            "encoder_rate_hz": round(self.encoder_frames / wall, 2) if wall > 0 else 0.0,
            "overruns": self.overruns,
            "max_late_ms": round(self.max_late_s * 1e3, 2),
            "max_late_at_s": None if self.max_late_at_s is None else round(self.max_late_at_s, 3),
            "step_cost_us_median": round(statistics.median(cost) / 1000, 2) if cost else None,
            "step_cost_us_p99": round(cost[int(0.99 * (len(cost) - 1))] / 1000, 2) if cost else None,
            "frames_accepted": 0, "frames_rejected": {}, "frames_lost": 0, "frames_resynced": 0,
            "stops_out_of_turn": 0, "frames_ignored": self.frames_ignored,
            "send_errors": self.send_errors,
            "bus_tx_dropped": getattr(self.bus, "tx_dropped", None),   # crane_local: copies a stalled peer missed
            "recv_errors": self._rx.count,
            "last_recv_error": self._rx.last,
            "final_state": RigState(self.drive.state).name,
            "state_at_exit": self.state_at_exit,
            "last_command_flags": self.last_flags,
            "realtime": self.realtime_report,
            "fault_code": FaultCode(self.drive.fault_code).name,
            "watchdog_gap_ms": self.drive.watchdog_gap_ms,
            "devices": {type(n).__name__: n.stats() for n in self.nodes},
        }
        for n in self.nodes:                      # the drive node's frame counts at the top, as before
            if n.drive:
                for k, v in n.stats().items():
                    if k in out and k != "frames_ignored":
                        out[k] = v
        return out


def serve(exp: RigProcessConfig, run: RigRunConfig, bus: can.BusABC, out=print) -> dict:
    """Run until SIGINT/SIGTERM (or `duration`), then close the bus and print the summary as one JSON line."""
    rig = RigProcess(exp, run, bus)
    if exp.telemetry.enabled:
        from dataclasses import asdict

        from runtime.telemetry import Telemetry

        def status() -> dict:
            return {"state": RigState(rig.drive.state).name, "fault_code": FaultCode(rig.drive.fault_code).name,
                    "mode": "lockstep" if run.lockstep else "realtime", "plant_steps": rig.steps,
                    "t": rig.plant.state.t,
                    **({"config": asdict(exp)} if exp.telemetry.status_includes_config else {})}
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
