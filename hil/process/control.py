"""`hil control`: the controller process, closing the loop with the rig only through CAN.

The loop sees devices, not frames (drivers/device.py): a Reading in SI units in, a DriveCommand
out; which CAN protocol carries them is the backend's business ([device] in the TOML).

States: DISABLED -> WAIT_SENSORS (first crank and sway samples) -> ENABLING (enable until the drive
reports it) -> RUNNING (trajectory and arrival hold, n + 1 cycles) -> DISABLING -> DONE, or STOPPED
by the safety supervisor (hil/process/supervisor.py) or a signal. The drive is left disabled on every exit path.

One cycle (real time): wait for the absolute deadline (sleep, then spin) -> hand received frames to
the backends -> Reading -> safety checks -> controller step -> drive command. In lockstep the wait
is for the sample that answers the previous command instead, so a run is bit-identical to the
offline simulator. Recording and telemetry are offered to bounded queues, never waited for.
The controller object is the same one the offline simulator runs.
"""
from __future__ import annotations

import sys
import time
import traceback
from dataclasses import dataclass

import numpy as np

from controller.base import Measurement
from controller.cases import make_controller
from controller.linkage import Linkage
from controller.trajectory import Trajectory
from drivers.device import DISABLE, DeviceError, DeviceSet, DriveCommand, DriveState
from hil.config import ExperimentConfig
from runtime.realtime import wait_until
from hil.process.supervisor import Supervisor
from runtime.row import COLUMNS, PHASES, TIMING_COLUMNS, row_of


_POLL, _CHECK, _CONTROLLER, _COMMAND, _OBSERVE = (TIMING_COLUMNS.index(p) for p in PHASES)
_WALL = TIMING_COLUMNS.index("wall_clock")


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
    """The controller on the bus. `devices` is the rig as the loop sees it (drivers/device.py);
    `observer` (optional) gets on_cycle(k, row, saturated) and on_event(kind, text); it must only
    queue work (runtime/offcycle.py), never do it."""

    def __init__(self, exp: ExperimentConfig, run: ControlRunConfig, devices: DeviceSet, observer=None):
        self.exp, self.run_cfg, self.devices = exp, run, devices
        n = exp.controller.nominal
        devices.max_frames = run.max_frames_per_cycle
        self.supervisor = Supervisor(exp.safety, Linkage(n.l1, n.l2), exp.dt, run.lockstep)
        self.ctrl = make_controller(run.case, exp.controller)
        self.traj = Trajectory(exp.trajectory, n)
        self.observer = observer
        self.period = exp.dt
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
        self.held_cycles = 0                        # real time: cycles with no fresh encoder sample (command held)
        self._stepped: tuple[int, float] | None = None   # (seq, t_sample) of the encoder sample last stepped on
        self._out = None                            # the controller's last output
        self._ref = None                            # and the reference it tracked
        self._t_ref = 0.0                           # the time of that reference [s from cycle 0]
        self._sent: dict[int, tuple[float, int]] = {}   # command token -> (wall time sent, cycle)
        self._last_answered: int | None = None
        self._last_sent: int | None = None
        self.t_start = time.monotonic()             # the events' t = 0
        self.t_cycle0: float | None = None         # time.monotonic() when cycle 0 began (timeseries time 0)
        self.window_max_jitter_us = 0.0             # for the progress display; reset by the reader

    # -- events ----------------------------------------------------------------
    def _event(self, kind: str, text: str) -> None:
        ev = {"t": round(time.monotonic() - self.t_start, 4), "kind": kind, "text": text}
        self.events.append(ev)
        if self.observer is not None:
            self.observer.on_event(kind, text)

    def _set_state(self, state: str) -> None:
        if state != self.state:
            self.state = state
            self._event("state", state)

    # -- devices ---------------------------------------------------------------
    def _read(self, now: float | None = None):
        """The current Reading; notes the command->answer latency when a new command shows applied."""
        r = self.devices.read(time.monotonic() if now is None else now)
        tok = r.answered
        if tok is not None and tok != self._last_answered:
            self._last_answered = tok
            sent = self._sent.pop(tok, None)
            if sent is not None and sent[1] >= 0:
                rx = r.answered_t if r.answered_t == r.answered_t and r.answered_t else time.time()
                self.timing[sent[1], 3] = (rx - sent[0]) * 1e6
        return r

    def _command(self, cmd: DriveCommand, k: int) -> int | None:
        token = self.devices.command(cmd, k)
        if token is not None:
            if len(self._sent) > 512:            # answers that never came (lost frames) must not pile up
                self._sent.clear()
            self._sent[token] = (time.time(), k)
        self._last_sent = token
        return token

    # -- safety supervisor -------------------------------------------------------
    def _check(self, now: float, running: bool, late: float = 0.0):
        if self.stop_signal:
            raise StopRun(f"stopped by {self.stop_signal}")
        if self.recording_error:
            raise StopRun(f"recording failed: {self.recording_error}")
        r = self._read(now)
        reason = self.supervisor.check(r, now, running and self.k >= 0, late)
        if reason:
            raise StopRun(reason)
        return r

    # -- one RUNNING cycle -------------------------------------------------------
    def _control(self, k: int, r, now: float | None = None) -> None:
        """Phases 3-5 of cycle k (runtime/row.py TIMING_UNITS), each timed into timing[k]. `now`: real
        time, when the cycle woke (time.monotonic())."""
        clock, tm = time.perf_counter, self.timing[k]
        t0 = clock()
        if now is None:
            dt, self._t_ref = self.period, k * self.period
        else:
            dt = self._sample_interval(r.crank_angle)
            # the reference at the time the cycle ran, not at k T: the catch-up cycles after a stall
            # must not track a reference the stall left behind (three 60-80 ms stalls: +37 mm more
            # overshoot on k T). Not on the samples' time either: a rig that cannot keep its clock
            # (emulated, 5-10x slower) would slow the trajectory down with it.
            self._t_ref = max(now - self.t_cycle0, 0.0)
        if dt is None:                 # no fresh encoder sample: the last command again (zero-order hold)
            out, ref = self._out, self._ref
            self.held_cycles += 1
        else:
            ref = self._ref = self.traj.sample(self._t_ref)
            out = self._out = self.ctrl.step(Measurement(r.crank_angle.value, r.sway_angle.value), ref, dt)
        t1 = clock()
        self._command(DriveCommand(out.current_cmd, enable=True), k)
        t2 = clock()
        row = row_of(k * self.period, out, ref)
        self.rows[k] = row
        self.saturated += out.saturated
        self.k = k
        if self.observer is not None:
            self.observer.on_cycle(k, row, out.saturated)
        tm[_CONTROLLER], tm[_COMMAND], tm[_OBSERVE] = (t1 - t0) * 1e6, (t2 - t1) * 1e6, (clock() - t2) * 1e6

    def _sample_interval(self, q) -> float | None:
        """Real time: how long the plant ran between the encoder sample the controller last stepped on
        and this one [s], or None when no new sample came. The controller's velocity estimate and its
        filters advance by that time, not by the control period: after the host held this process up
        for 50 ms, the first cycle sees 50 ms of travel at once, and the catch-up cycles that follow
        read no new sample. Differencing those over 1 ms each read a velocity spike and then zero (a
        4 ms stall at 0.1 m/s read -1.8 m/s, and the DOB sent the current to its 30 A limit)."""
        prev, self._stepped = self._stepped, (q.seq, q.t_sample)
        if prev is None:
            return self.period
        frames = q.seq - prev[0]
        if frames <= 0:
            self._stepped = prev
            return None
        if q.sync_driven:              # sampled when its SYNC went out: the SYNCs' own spacing
            span = q.t_sample - prev[1]
            if 0.0 < span < 1.0:
                return span
        return frames * q.period

    # -- phases ------------------------------------------------------------------
    def _discard_backlog(self) -> int:
        """Frames queued since the bus opened (start-up can take seconds: Zenoh, real-time set-up)
        are stale, and the socket may have overflowed meanwhile: read them away (bus.log still gets
        them), then follow the counters afresh. Bounded, so a flood cannot hold the start."""
        dev, n = self.devices, 0
        while n < 100_000 and dev.recv(0.0) is not None:
            n += 1
        dev.forget_sequences()
        if n:
            self._event("backlog", f"{n} frame(s) queued before the start discarded")
        return n

    def _poll_until(self, done, timeout: float, what: str, keepalive: bool = False) -> None:
        """Handle frames until done(reading) or a stop; StopRun(what) after `timeout` s. `keepalive`:
        before the run, let SYNC-sampled nodes be heard (DeviceSet.keepalive)."""
        end = time.monotonic() + timeout
        while not done(r := self._read()):
            if self.stop_signal:
                raise StopRun(f"stopped by {self.stop_signal}")
            if r.alarm:                    # e.g. another node's NMT took the drive out of OPERATIONAL: no answer will come
                raise StopRun(r.alarm)
            now = time.monotonic()
            if now > end:
                raise StopRun(what)
            if keepalive:
                self.devices.keepalive(now)
            self.devices.poll(time.monotonic(), min(0.01, end - now))

    def _wait_sensors(self) -> None:
        self._set_state("WAIT_SENSORS")
        self._discard_backlog()
        t = self.exp.safety.first_contact_timeout_s

        def missing(r) -> list[str]:
            return [n for n, s in (("crank_angle (encoder)", r.crank_angle), ("sway_angle (PSD camera)", r.sway_angle))
                    if s.count == 0]
        t_start = time.monotonic()

        def done(r) -> bool:
            # frames that keep arriving but fail their checks will not pass later: say so at once
            bad = [f"{n}: {s.rejected_since}" for n, s in (("crank_angle", r.crank_angle), ("sway_angle", r.sway_angle))
                   if s.count == 0 and s.rejected_since]
            if bad and time.monotonic() - t_start > 1.0:
                raise StopRun("no usable samples: " + "; ".join(bad))
            return not missing(r)
        try:
            self._poll_until(done, t, "", keepalive=True)
        except StopRun as stop:
            if stop.reason:
                raise
            raise StopRun(f"no {' and '.join(missing(self.devices.read(time.monotonic())))} samples from the rig within {t} s "
                          "(is `hil rig` running on this bus, and does [device] describe it?)") from None
        if self._read().drive_state is DriveState.FAULT:
            if not self.run_cfg.fault_reset:
                raise StopRun("rig is in FAULT before the run; clear it with `hil control --fault-reset`")
            self._fault_reset()

    def _fault_reset(self) -> None:
        """FAULT_RESET until the drive reports it applied with the fault cleared (every 20 ms, up to
        enable_timeout_s)."""
        timeout = self.exp.safety.enable_timeout_s
        end = time.monotonic() + timeout
        while True:
            token = self._command(DriveCommand(fault_reset=True), -1)
            self._event("fault_reset", f"FAULT_RESET sent (token {token})")
            resend = time.monotonic() + 0.02
            while time.monotonic() < resend:
                if self.stop_signal:
                    raise StopRun(f"stopped by {self.stop_signal}")
                self.devices.poll(time.monotonic(), 0.005)
                r = self._read()
                if r.answered == token:
                    if r.drive_state is not DriveState.FAULT:
                        return
                    break
            if time.monotonic() > end:
                raise StopRun(f"rig still in FAULT {timeout} s after FAULT_RESET")

    def _wait_answer(self, token) -> None:
        t = self.exp.safety.lockstep_timeout_s
        self._poll_until(lambda r: r.answered == token, t,
                         f"encoder silent: no answer to drive command {token} within {t} s")

    def _run_lockstep(self) -> None:
        # A disabled command first: its answer proves the link and ends the rig's handshake, so no
        # handshake sample can be mistaken for the answer to the first ENABLE. Then enable with zero
        # current, one answered command at a time, until the drive reports ENABLED (one command for
        # protocol v1, three CiA 402 transitions): the rig steps the plant only while the drive stays
        # enabled, so cycle 0 starts from the state the offline simulator starts from.
        self._set_state("ENABLING")
        self._wait_answer(self._command(DISABLE, -1))
        for _ in range(10):
            r = self._check(time.monotonic(), running=False)
            if r.drive_state is DriveState.ENABLED:
                break
            self._wait_answer(self._command(DriveCommand(enable=True), -1))
        else:
            raise StopRun(f"drive not ENABLED after 10 enable commands (it reports {r.drive_state.value})")
        self._set_state("RUNNING")
        n = self.exp.n_steps
        clock = time.perf_counter
        self.t_cycle0 = time.monotonic()
        for k in range(n + 1):
            t0 = clock()
            self.timing[k, _WALL] = time.time()
            r = self._check(time.monotonic(), running=True)
            self.timing[k, _CHECK] = (clock() - t0) * 1e6    # no poll phase: the answer wait polls (latency_us)
            self._control(k, r)
            self.timing[k, 2] = (clock() - t0) * 1e6
            self._wait_answer(self._last_sent)

    def _run_realtime(self) -> None:
        period, spin = self.period, self.exp.realtime.spin_us * 1e-6
        dev, n = self.devices, self.exp.n_steps
        clock = time.monotonic
        j = 0
        base = clock() + period
        self._set_state("ENABLING")
        enable_end = base + self.exp.safety.enable_timeout_s
        while True:                                   # ENABLE with zero current until the drive says so
            now = wait_until(base + j * period, spin)
            dev.poll(now)
            r = self._check(now, running=False, late=now - (base + j * period))
            if r.drive_state is DriveState.ENABLED:
                break
            if now > enable_end:
                raise StopRun(f"drive not ENABLED {self.exp.safety.enable_timeout_s} s after the ENABLE command "
                              f"(it reports {r.drive_state.value})")
            # one disabled command first: a drive enables on an edge only (virtual_rig/drive.py, CiA 402)
            self._command(DriveCommand(enable=bool(j)), -1)
            j += 1
        self._set_state("RUNNING")
        base = base + (j + 1) * period
        self.t_cycle0 = base                          # cycle k is due at base + k period
        timing = self.timing
        for k in range(n + 1):
            deadline = base + k * period
            now = wait_until(deadline, spin, clock)
            timing[k, _WALL] = time.time()
            jit = (now - deadline) * 1e6
            timing[k, 1] = jit
            if jit > self.window_max_jitter_us:
                self.window_max_jitter_us = jit
            t_p = time.perf_counter()
            dev.poll(now)
            t_c = time.perf_counter()
            r = self._check(now, running=True, late=now - deadline)
            timing[k, _POLL], timing[k, _CHECK] = (t_c - t_p) * 1e6, (time.perf_counter() - t_c) * 1e6
            self._control(k, r, now)
            end = clock()
            timing[k, 2] = (end - now) * 1e6
            if end > deadline + period:
                self.overruns += 1

    def run(self) -> str:
        """Run to completion or to a safety stop; returns "completed" or the stop reason."""
        reason = "completed"
        try:
            self._set_state("STARTING")
            try:
                self.devices.start(time.monotonic() + self.exp.safety.first_contact_timeout_s)
            except DeviceError as exc:
                raise StopRun(f"device start-up failed: {exc}") from None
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
        """Quick stop then disable, zero current, on every exit path (each backend's stop())."""
        self.devices.stop()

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
        rejected, lost = self.devices.frame_counts()
        return {"cycle": k1 - 1, "cycles": k1 - k0, "state": self.state,
                "wake_jitter_us": {"median": _pct(t[:, 1], 50), "p99": _pct(t[:, 1], 99), "max": _pct(t[:, 1], 100)},
                "compute_us": {"median": _pct(t[:, 2], 50), "max": _pct(t[:, 2], 100)},
                "latency_us": {"median": _pct(t[:, 3], 50), "max": _pct(t[:, 3], 100)},
                "overruns_total": self.overruns, "frames_rejected_total": rejected,
                "frames_lost_total": lost, "error_frames_total": self.devices.error_frames}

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
            # where each cycle's compute time goes (runtime/row.py TIMING_UNITS)
            "phases_us": {p: {"median": _pct(t[:, j], 50), "p99": _pct(t[:, j], 99)}
                          for p, j in zip(PHASES, (_POLL, _CHECK, _CONTROLLER, _COMMAND, _OBSERVE))},
        }
