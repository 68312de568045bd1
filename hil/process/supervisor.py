"""The safety supervisor: pure checks of a `Reading` (drivers/device.py), no I/O and no clocks.

`check()` returns the reason to stop, or None. It sees SI values and sample numbers only, so the
same rules hold for every device backend: a silent sensor, a drive fault or dropping out of
ENABLED mid-run, a device alarm (replay, second sender, sensor range), a sample the plant cannot
produce (plausibility), an invalid sway angle, the soft limits and the sway limit.
"""
from __future__ import annotations

import math

from controller.linkage import Linkage
from drivers.device import DriveState, Reading


class Supervisor:
    def __init__(self, safety, linkage: Linkage, period: float, lockstep: bool = False):
        """`safety`: hil.config.SafetyConfig; `period`: the control period [s]."""
        self.s, self.linkage, self.lockstep = safety, linkage, lockstep
        self.sensor_timeout = safety.sensor_timeout_periods * period   # [s]
        self._stall = period / 2                                         # lateness noted as a stall [s]
        self.sway_limit = math.radians(safety.sway_limit_deg)           # [rad]
        self.max_sway_rate = math.radians(safety.max_sway_rate_deg_s)   # [rad/s]
        # quantisation slack of the plausibility check: two counts of any encoder finer than 5e-5 rad
        # per count, at the largest J of the linkage (J <= 2 l1): 0.15 mm
        self._slack = 2 * 5e-5 * 2 * linkage.l1
        self.reset()

    def reset(self) -> None:
        self._x_prev: tuple[int, float, float] | None = None   # (seq, trolley_position [m], t_sample [s]) last checked
        self._th_prev: tuple[int, float, float] | None = None  # (seq, sway_angle [rad], t_sample [s])
        self._implausible: str | None = None              # latched: one bad sample stops the run
        self._away: list[list[float]] = []               # real time: [from, to] [s] the host held this loop up

    def check(self, r: Reading, now: float, running: bool, late: float = 0.0) -> str | None:
        """`running`: the drive must be ENABLED (a RUNNING cycle after the first). `late` [s]: how late
        this cycle woke. A host that stalled the controller has most likely stalled the rig too, which
        then had no chance to answer: a sensor is silent only for the time the controller was there to
        hear it. That is the whole stall, not this cycle's lateness: the catch-up cycles after a
        stall are less late each by a period while only their compute time passes."""
        s = self.s
        q, th = r.crank_angle, r.sway_angle
        if not self.lockstep:
            self._note_away(now, late)
            for name, smp in (("encoder", q), ("PSD camera", th)):
                silence = smp.silence(now)
                away = max(late, self._away_within(now - silence, now))
                age = silence - away
                if age > self.sensor_timeout:
                    what = "no answer to SYNC" if smp.sync_driven else "no valid frame"
                    why = f"; {smp.rejected_since}" if smp.rejected_since else ""
                    if away > 0.0005:
                        why = f"; the host held the controller up for {away * 1e3:.1f} ms of it, not counted" + why
                    return (f"{name} silent: {what} for {age * 1e3:.1f} ms "
                            f"(limit {s.sensor_timeout_periods:g} control periods = {self.sensor_timeout * 1e3:.1f} ms){why}")
        if r.drive_state is DriveState.FAULT:
            return f"rig reports FAULT ({r.fault or 'fault code not reported yet'})"
        if running and r.drive_state is not DriveState.ENABLED:
            return f"rig reports the drive {r.drive_state.value} during the run"
        if r.alarm:
            return r.alarm
        x = self.linkage.position(q.value)                  # eq. (12)
        reason = self._plausible(q, x, th)
        if reason:
            return reason
        if not th.valid:
            return "PSD camera reports its sway_angle not VALID"
        if not s.position_min <= x <= s.position_max:
            return f"trolley_position {x:.4f} m outside the soft limits [{s.position_min}, {s.position_max}] m"
        if abs(th.value) > self.sway_limit:
            return f"sway_angle {math.degrees(th.value):.2f} deg beyond the limit +-{s.sway_limit_deg} deg"
        return None

    def _note_away(self, now: float, late: float) -> None:
        """The controller was away over [now - late, now]; overlapping stalls (a stall and its catch-up
        cycles) are one interval. The last few are kept: a silence spans a few periods only."""
        if late <= self._stall:                  # wake-up jitter: this cycle's own lateness covers it
            return
        a = self._away
        if a and now - late <= a[-1][1]:
            a[-1][0], a[-1][1] = min(a[-1][0], now - late), now
        else:
            a.append([now - late, now])
            if len(a) > 8:
                del a[0]

    def _away_within(self, t0: float, t1: float) -> float:
        return sum(max(0.0, min(b, t1) - max(a, t0)) for a, b in self._away)

    def _span(self, smp, prev_seq: int, prev_t: float) -> tuple[int, float]:
        """(frames, seconds) between two samples of one sensor, as the plant saw them.
        On SYNC: the SYNCs they answer went out that far apart (the drive samples at the SYNC; the
        counter is this side's count of answers). On the sensor's own clock: the sample numbers, but
        never more than the arrivals show plus the longest a frame may be held up on the way (the
        sensor timeout): a spoofer who steps the counter by 100 buys 100 periods of travel only if it
        also waits for them. At least one period either way (a backlog read at once)."""
        frames = max(smp.seq - prev_seq, 1)
        by_count, by_time = frames * smp.period, smp.t_sample - prev_t
        if smp.sync_driven:
            return frames, max(by_count, by_time)
        return frames, max(smp.period, min(by_count, by_time + self.sensor_timeout))

    def _plausible(self, q, x: float, th) -> str | None:
        """A sample the plant cannot produce since the previous one is spoofed or corrupt (latched)."""
        if self._implausible:
            return self._implausible
        s, prev = self.s, self._x_prev
        if prev is None or q.seq != prev[0]:
            if prev is not None:
                frames, span = self._span(q, prev[0], prev[2])
                dx = abs(x - prev[1])
                if dx > s.max_trolley_speed * span + self._slack:
                    self._implausible = (
                        f"ENCODER jump of {dx * 1e3:.1f} mm in {frames} frame(s) / {span * 1e3:.1f} ms "
                        f"({dx / span:.2f} m/s, beyond safety.max_trolley_speed = {s.max_trolley_speed:g} m/s): "
                        "a spoofed or corrupted sample, or a trolley out of control")
            self._x_prev = (q.seq, x, q.t_sample)
        prev = self._th_prev
        if prev is None or th.seq != prev[0]:
            if prev is not None and math.isfinite(th.value) and math.isfinite(prev[1]):
                frames, span = self._span(th, prev[0], prev[2])
                step = abs(th.value - prev[1])
                if step > self.max_sway_rate * span + 1e-5:
                    self._implausible = self._implausible or (
                        f"PSD_ANGLE jump of {math.degrees(step):.3f} deg in {frames} frame(s) / {span * 1e3:.1f} ms "
                        f"(beyond safety.max_sway_rate_deg_s = {s.max_sway_rate_deg_s:g}): a spoofed or corrupted "
                        "sample, or a load out of control")
            self._th_prev = (th.seq, th.value, th.t_sample)
        return self._implausible
