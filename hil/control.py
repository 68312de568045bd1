"""`hil control`: the controller process, closing the loop with the rig only through CAN.

States: DISABLED -> WAIT_SENSORS (first ENCODER and PSD_ANGLE) -> ENABLING (ENABLE until the drive
reports it) -> RUNNING (trajectory and arrival hold, n + 1 cycles) -> DISABLING -> DONE, or STOPPED
by the safety supervisor or a signal. The drive is left disabled on every exit path.

One cycle (real time): wait for the absolute deadline (sleep, then spin) -> drain received frames
-> drivers update -> safety checks -> controller step -> DRIVE_CMD. In lockstep the wait is for
the ENCODER frame that echoes the previous DRIVE_CMD instead, so a run is bit-identical to the
offline simulator. Recording and telemetry are offered to bounded queues, never waited for.
The controller object is the same one the offline simulator runs.
"""
from __future__ import annotations

import math
import sys
import time
import traceback
from dataclasses import dataclass

import numpy as np

from controller.base import Measurement
from controller.cases import make_controller
from controller.linkage import Linkage
from controller.trajectory import Trajectory
from drivers.devices import Encoder, PsdCamera, RigLink
from drivers.protocol import DriveFlags, EncoderFrame, FaultCode, PsdStatus, Reason, RigState
from hil.config import ExperimentConfig
from hil.realtime import wait_until
from hil.simulate import COLUMNS

ENABLE, QUICK_STOP, FAULT_RESET = int(DriveFlags.ENABLE), int(DriveFlags.QUICK_STOP), int(DriveFlags.FAULT_RESET)

# Per-cycle timing columns (timing.csv); NaN where not measured.
TIMING_COLUMNS = ("cycle", "wake_jitter_us", "compute_us", "latency_us")


@dataclass(frozen=True)
class ControlRunConfig:
    case: int = 5
    lockstep: bool = False
    fault_reset: bool = False      # send FAULT_RESET when the rig is found in FAULT before the run
    max_frames_per_cycle: int = 200  # drain bound: a flood cannot stall a cycle


class StopRun(Exception):
    def __init__(self, reason: str):
        super().__init__(reason)
        self.reason = reason


def _pct(a: np.ndarray, q: float) -> float | None:
    a = a[~np.isnan(a)]
    return None if a.size == 0 else round(float(np.percentile(a, q)), 2)


class ControlProcess:
    """The controller on the bus. `observer` (optional) gets on_cycle(k, row, saturated) and
    on_event(kind, text); it must only queue work (hil/offcycle.py), never do it."""

    def __init__(self, exp: ExperimentConfig, run: ControlRunConfig, link: RigLink, observer=None):
        self.exp, self.run_cfg, self.link = exp, run, link
        n, s = exp.controller.nominal, exp.safety
        # the configured linkage (soft limits are in metres), and the frame periods the plausibility
        # checks need: in lockstep the rig sends one ENCODER per control period
        enc_period = exp.dt if run.lockstep else 1.0 / exp.encoder.rate_hz
        link.encoder = Encoder(n.counts_per_rev, n.gear_ratio, Linkage(n.l1, n.l2), enc_period, s.max_trolley_speed)
        link.psd = PsdCamera(1.0 / exp.psd.rate_hz, math.radians(s.max_sway_rate_deg_s))
        self.ctrl = make_controller(run.case, exp.controller)
        self.traj = Trajectory(exp.trajectory, n)
        self.observer = observer
        self.period = exp.dt
        self.sensor_timeout = exp.safety.sensor_timeout_periods * self.period
        self.sway_limit = math.radians(exp.safety.sway_limit_deg)   # [rad], checked every cycle
        self.stop_signal: str | None = None         # set from a signal handler
        self.recording_error: str | None = None     # set by the CSV writer thread when a write fails
        self.state = "DISABLED"
        self.events: list[dict] = []
        n_rows = exp.n_steps + 1
        self.rows = np.full((n_rows, len(COLUMNS)), np.nan)
        self.timing = np.full((n_rows, len(TIMING_COLUMNS)), np.nan)
        self.timing[:, 0] = np.arange(n_rows)
        self.k = -1                                 # last completed RUNNING cycle
        self.overruns = 0
        self.saturated = 0
        self._sent_wall = [0.0] * 256               # DRIVE_CMD counter -> wall time sent
        self._sent_cycle = [-1] * 256
        self._last_echo = -1
        self._last_sent = -1
        self._t_start = time.monotonic()
        self.window_max_jitter_us = 0.0             # for the progress display; reset by the reader

    # -- events ----------------------------------------------------------------
    def _event(self, kind: str, text: str) -> None:
        ev = {"t": round(time.monotonic() - self._t_start, 4), "kind": kind, "text": text}
        self.events.append(ev)
        if self.observer is not None:
            self.observer.on_event(kind, text)

    def _set_state(self, state: str) -> None:
        if state != self.state:
            self.state = state
            self._event("state", state)

    # -- frames ----------------------------------------------------------------
    def _take(self, msg, now: float):
        f = self.link.handle(msg, now)
        if type(f) is EncoderFrame and f.echo != self._last_echo:
            self._last_echo = f.echo
            k = self._sent_cycle[f.echo]
            if k >= 0:
                rx = msg.timestamp or time.time()
                self.timing[k, 3] = (rx - self._sent_wall[f.echo]) * 1e6
                self._sent_cycle[f.echo] = -1
        return f

    def _drain(self, now: float) -> None:
        link = self.link
        for _ in range(self.run_cfg.max_frames_per_cycle):
            msg = link.recv(0.0)
            if msg is None:
                return
            self._take(msg, now)

    def _command(self, current: float, flags: int, k: int) -> int:
        counter = self.link.drive.command(current, flags, k)
        self._sent_wall[counter] = time.time()
        self._sent_cycle[counter] = k if k >= 0 else -1
        self._last_sent = counter
        return counter

    # -- safety supervisor -------------------------------------------------------
    def _check(self, now: float, running: bool) -> None:
        link, s = self.link, self.exp.safety
        if self.stop_signal:
            raise StopRun(f"stopped by {self.stop_signal}")
        if self.recording_error:
            raise StopRun(f"recording failed: {self.recording_error}")
        if not self.run_cfg.lockstep:
            for name, dev in (("encoder", link.encoder), ("PSD camera", link.psd)):
                age = dev.age(now)
                if age > self.sensor_timeout:
                    raise StopRun(f"{name} silent: no valid frame for {age * 1e3:.1f} ms "
                                  f"(limit {s.sensor_timeout_periods:g} control periods = {self.sensor_timeout * 1e3:.1f} ms)")
        drive = link.drive
        st = drive.status
        if drive.fault or (st is not None and st.state == RigState.FAULT):
            if st is None or st.state != RigState.FAULT:
                code = "fault code not reported yet"
            elif st.fault_code in FaultCode._value2member_map_:
                code = FaultCode(st.fault_code).name
            else:
                code = f"unknown fault code {st.fault_code}"
            raise StopRun(f"rig reports FAULT ({code})")
        if running and self.k >= 0 and not drive.enabled:
            raise StopRun("rig reports the drive disabled during the run")
        if link.foreign_drive_cmds:
            raise StopRun(f"a second sender on DRIVE_CMD 0x{self.exp.protocol.drive_cmd_id:03x}: "
                          f"{link.foreign_drive_cmds} frame(s) this controller did not send "
                          "(another controller or a spoofer on the bus)")
        rej = link.codec.stats.rejected
        if rej[Reason.STALE_COUNTER.value] or rej[Reason.OUT_OF_SEQUENCE.value]:
            last = next((r for r in reversed(link.rejections)
                         if r.reason in (Reason.STALE_COUNTER, Reason.OUT_OF_SEQUENCE)), None)
            what = f"0x{last.can_id:03x} {last.detail}" if last else "a rig frame"
            raise StopRun(f"rig frame out of sequence ({what}): a replayed frame, a second sender "
                          "or a rig that restarted")
        for dev in (link.encoder, link.psd):
            if dev.implausible:
                raise StopRun(dev.implausible)
        if link.psd.last.status & PsdStatus.OUT_OF_RANGE:
            raise StopRun("PSD camera reports the light spot out of range")
        if not link.psd.valid:
            raise StopRun("PSD camera reports its sway_angle not VALID")
        x = link.encoder.trolley_position
        if not s.position_min <= x <= s.position_max:
            raise StopRun(f"trolley_position {x:.4f} m outside the soft limits [{s.position_min}, {s.position_max}] m")
        sway = link.psd.sway_angle
        if abs(sway) > self.sway_limit:
            raise StopRun(f"sway_angle {math.degrees(sway):.2f} deg beyond the limit +-{s.sway_limit_deg} deg")

    # -- one RUNNING cycle -------------------------------------------------------
    def _control(self, k: int) -> None:
        link, dt = self.link, self.period
        m = Measurement(link.encoder.counts, link.psd.sway_angle)
        ref = self.traj.sample(k * dt)
        out = self.ctrl.step(m, ref, dt)
        self._command(out.current_cmd, ENABLE, k)
        row = (k * dt, out.trolley_position, ref.position, out.position_error, out.trolley_velocity,
               out.sway_angle, ref.sway, out.sliding, out.disturbance_estimate, out.accel_ref, out.current_cmd)
        self.rows[k] = row
        self.saturated += out.saturated
        self.k = k
        if self.observer is not None:
            self.observer.on_cycle(k, row, out.saturated)

    # -- phases ------------------------------------------------------------------
    def _discard_backlog(self) -> int:
        """Frames queued since the bus opened (start-up can take seconds: Zenoh, real-time set-up)
        are stale, and the socket may have overflowed meanwhile: read them away (bus.log still gets
        them), then follow the counters afresh. Bounded, so a flood cannot hold the start."""
        link, n = self.link, 0
        while n < 100_000 and link.recv(0.0) is not None:
            n += 1
        link.codec.forget_sequences()
        if n:
            self._event("backlog", f"{n} frame(s) queued before the start discarded")
        return n

    def _wait_sensors(self) -> None:
        self._set_state("WAIT_SENSORS")
        self._discard_backlog()
        link = self.link
        end = time.monotonic() + self.exp.safety.first_contact_timeout_s
        while link.encoder.last is None or link.psd.last is None:
            if self.stop_signal:
                raise StopRun(f"stopped by {self.stop_signal}")
            now = time.monotonic()
            if now > end:
                missing = [n for n, d in (("ENCODER", link.encoder), ("PSD_ANGLE", link.psd)) if d.last is None]
                raise StopRun(f"no {' and '.join(missing)} frames from the rig within "
                              f"{self.exp.safety.first_contact_timeout_s} s (is `hil rig` running on this bus?)")
            msg = link.recv(0.05)
            if msg is not None:
                self._take(msg, time.monotonic())
        if link.drive.fault:
            if not self.run_cfg.fault_reset:
                raise StopRun("rig is in FAULT before the run; clear it with `hil control --fault-reset`")
            self._fault_reset()

    def _fault_reset(self) -> None:
        """FAULT_RESET until an ENCODER frame that echoes it shows the fault cleared (every 20 ms, up to
        enable_timeout_s); the RIG_STATUS seen before the reset is forgotten, it is stale now."""
        link = self.link
        timeout = self.exp.safety.enable_timeout_s
        end = time.monotonic() + timeout
        while True:
            counter = self._command(0.0, FAULT_RESET, -1)
            link.drive.status = None
            self._event("fault_reset", f"FAULT_RESET sent (counter {counter})")
            resend = time.monotonic() + 0.02
            while time.monotonic() < resend:
                if self.stop_signal:
                    raise StopRun(f"stopped by {self.stop_signal}")
                msg = link.recv(0.005)
                if msg is not None:
                    self._take(msg, time.monotonic())
                if self._last_echo == counter:
                    if not link.drive.fault:
                        return
                    break
            if time.monotonic() > end:
                raise StopRun(f"rig still in FAULT {timeout} s after FAULT_RESET")

    def _wait_echo(self, counter: int) -> None:
        link = self.link
        end = time.monotonic() + self.exp.safety.lockstep_timeout_s
        while True:
            if self.stop_signal:
                raise StopRun(f"stopped by {self.stop_signal}")
            now = time.monotonic()
            if now > end:
                raise StopRun(f"encoder silent: no ENCODER echo of DRIVE_CMD {counter} "
                              f"within {self.exp.safety.lockstep_timeout_s} s")
            msg = link.recv(min(0.05, end - now))
            if msg is None:
                continue
            f = self._take(msg, time.monotonic())
            if type(f) is EncoderFrame and f.echo == counter:
                return

    def _run_lockstep(self) -> None:
        # A disabled DRIVE_CMD first: its echo proves the link and ends the rig's handshake, so no
        # handshake ENCODER frame can be mistaken for the echo of the first ENABLE.
        self._set_state("ENABLING")
        self._wait_echo(self._command(0.0, 0, -1))
        self._set_state("RUNNING")
        n = self.exp.n_steps
        clock = time.perf_counter
        for k in range(n + 1):
            t0 = clock()
            self._check(time.monotonic(), running=True)
            self._control(k)
            self.timing[k, 2] = (clock() - t0) * 1e6
            self._wait_echo(self._last_sent)

    def _run_realtime(self) -> None:
        period, spin = self.period, self.exp.realtime.spin_us * 1e-6
        link, n = self.link, self.exp.n_steps
        clock = time.monotonic
        j = 0
        base = clock() + period
        self._set_state("ENABLING")
        enable_end = base + self.exp.safety.enable_timeout_s
        while True:                                   # ENABLE with zero current until the drive says so
            now = wait_until(base + j * period, spin)
            self._drain(now)
            self._check(now, running=False)
            if link.drive.enabled:
                break
            if now > enable_end:
                raise StopRun(f"drive not ENABLED {self.exp.safety.enable_timeout_s} s after the ENABLE command")
            # one disabled command first: the drive enables on an edge only (virtual_rig/drive.py)
            self._command(0.0, ENABLE if j else 0, -1)
            j += 1
        self._set_state("RUNNING")
        base = base + (j + 1) * period
        timing = self.timing
        for k in range(n + 1):
            deadline = base + k * period
            now = wait_until(deadline, spin, clock)
            jit = (now - deadline) * 1e6
            timing[k, 1] = jit
            if jit > self.window_max_jitter_us:
                self.window_max_jitter_us = jit
            self._drain(now)
            self._check(now, running=True)
            self._control(k)
            end = clock()
            timing[k, 2] = (end - now) * 1e6
            if end > deadline + period:
                self.overruns += 1

    def run(self) -> str:
        """Run to completion or to a safety stop; returns "completed" or the stop reason."""
        reason = "completed"
        try:
            self._wait_sensors()
            if self.run_cfg.lockstep:
                self._run_lockstep()
            else:
                self._run_realtime()
            self._set_state("DISABLING")
        except StopRun as stop:
            reason = stop.reason
            self._event("safety_stop", reason)
            self._set_state("STOPPED")
        except Exception as exc:      # a defect, not a safety stop: still disable and record everything
            traceback.print_exc(file=sys.stderr)
            reason = f"internal error: {type(exc).__name__}: {exc}"
            self._event("internal_error", reason)
            self._set_state("STOPPED")
        finally:
            self._disable()
        if reason == "completed":
            self._set_state("DONE")
        return reason

    def _disable(self) -> None:
        """QUICK_STOP then plain disable, zero current: on every exit path."""
        for flags in (QUICK_STOP, 0):
            try:
                self._command(0.0, flags, -1)
            except Exception:        # the bus itself may be gone; nothing else can be done here
                pass
            time.sleep(0.002)

    # -- results -------------------------------------------------------------------
    @property
    def cycles(self) -> int:
        return self.k + 1

    def data(self) -> dict[str, np.ndarray]:
        rows = self.rows[: self.cycles]
        return {c: rows[:, j] for j, c in enumerate(COLUMNS)}

    def timing_window(self, k0: int, k1: int) -> dict:
        """Timing figures of cycles k0..k1-1 (telemetry's once-a-second message)."""
        t = self.timing[k0:k1]
        st = self.link.codec.stats
        return {"cycle": k1 - 1, "cycles": k1 - k0, "state": self.state,
                "wake_jitter_us": {"median": _pct(t[:, 1], 50), "p99": _pct(t[:, 1], 99), "max": _pct(t[:, 1], 100)},
                "compute_us": {"median": _pct(t[:, 2], 50), "max": _pct(t[:, 2], 100)},
                "latency_us": {"median": _pct(t[:, 3], 50), "max": _pct(t[:, 3], 100)},
                "overruns_total": self.overruns, "frames_rejected_total": st.rejected_total,
                "frames_lost_total": st.lost}

    def timing_summary(self) -> dict:
        t = self.timing[: self.cycles]
        jit, comp, lat = t[:, 1], t[:, 2], t[:, 3]
        return {
            "mode": "lockstep" if self.run_cfg.lockstep else "realtime",
            "rate_hz": self.exp.control_rate_hz,
            "cycles": self.cycles,
            "wake_jitter_us": {"median": _pct(jit, 50), "p99": _pct(jit, 99), "p99.9": _pct(jit, 99.9),
                               "max": _pct(jit, 100)},
            "compute_us": {"median": _pct(comp, 50), "p99": _pct(comp, 99), "max": _pct(comp, 100)},
            "overruns": self.overruns,
            # a stop found at a cycle's wake-up ends the run before that cycle counts: its lateness here
            "stop_cycle_wake_jitter_us": (None if self.cycles >= len(self.timing) or np.isnan(self.timing[self.cycles, 1])
                                          else round(float(self.timing[self.cycles, 1]), 2)),
            "latency_us": {"median": _pct(lat, 50), "p99": _pct(lat, 99), "max": _pct(lat, 100),
                           "measured": int(np.count_nonzero(~np.isnan(lat)))},
        }
