"""The safety supervisor on hand-made Readings: no bus, no backend. Each rule must stop with a
reason that names it, and a healthy reading must pass."""
import math

import pytest

from controller.linkage import Linkage
from drivers.device import DriveState, Reading, Sample
from hil.config import SafetyConfig
from hil.process.supervisor import Supervisor

LK = Linkage(0.77, 0.8)


def q_at(x: float) -> float:
    lo, hi = -1.5, 1.5                  # eq. (12) is monotonic in q: bisection
    for _ in range(80):
        mid = (lo + hi) / 2
        lo, hi = (mid, hi) if LK.position(mid) < x else (lo, mid)
    return lo


def reading(x=0.5, deg=0.0, t=0.0, seq=0, valid=True, state=DriveState.ENABLED, **kw) -> Reading:
    r = Reading(crank_angle=Sample(q_at(x), True, t, seq, 0.001, 1, t_sample=t),
                sway_angle=Sample(math.radians(deg), valid, t, seq, 0.001, 1, t_sample=t), drive_state=state)
    for k, v in kw.items():
        setattr(r, k, v)
    return r


def sup(lockstep=False, **safety) -> Supervisor:
    return Supervisor(SafetyConfig(**safety), LK, 0.001, lockstep)


def test_healthy_readings_pass_as_the_trolley_moves():
    s = sup()
    for k in range(100):
        assert s.check(reading(x=0.5 + 0.001 * k, deg=0.01 * k, t=k * 1e-3, seq=k), k * 1e-3, True) is None


def test_silence_counts_in_control_periods_and_not_in_lockstep():
    r = reading(t=0.0)
    assert sup().check(r, 0.0049, True) is None
    assert sup().check(r, 0.0051, True).startswith("encoder silent: no valid frame for 5.1 ms")
    r.crank_angle.t = 0.005
    assert sup().check(r, 0.0051, True).startswith("PSD camera silent")
    assert sup(lockstep=True).check(r, 100.0, True) is None     # a slow rig in lockstep is not a fault


@pytest.mark.parametrize("state, running, expect", [
    (DriveState.FAULT, False, "rig reports FAULT (EMCY 0x2310 overcurrent)"),
    (DriveState.DISABLED, True, "rig reports the drive disabled during the run"),
    (DriveState.STOPPING, True, "rig reports the drive stopping during the run"),
    (DriveState.DISABLED, False, None),                          # before the run: expected
])
def test_drive_state(state, running, expect):
    r = reading(state=state, fault="EMCY 0x2310 overcurrent" if state is DriveState.FAULT else None)
    assert sup().check(r, 0.0, running) == expect


def test_a_fault_without_its_code_says_so():
    assert "fault code not reported yet" in sup().check(reading(state=DriveState.FAULT), 0.0, False)


def test_device_alarm_is_the_reason():
    assert sup().check(reading(alarm="a second sender on DRIVE_CMD"), 0.0, True) == "a second sender on DRIVE_CMD"


def test_plausibility_uses_the_sample_numbers():
    s = sup()
    assert s.check(reading(x=0.5, seq=0), 0.0, True) is None
    # 15 mm after 10 sample periods is 1.5 m/s: plausible; the same 15 mm in one period is not
    assert s.check(reading(x=0.515, seq=10, t=0.01), 0.01, True) is None
    why = s.check(reading(x=0.530, seq=11, t=0.011), 0.011, True)
    assert why.startswith("ENCODER jump of 15.0 mm in 1 frame(s)")
    assert s.check(reading(x=0.530, seq=12, t=0.012), 0.012, True) == why      # latched


@pytest.mark.parametrize("direction", [1.0, -1.0])
@pytest.mark.parametrize("frames, mm, stops", [
    (3, 5.8, False),     # 3 periods at 2 m/s: 6.0 mm (+0.15 mm quantisation slack) may pass
    (3, 6.5, True),      # beyond it: one period more of allowance would let it through
    (1, 2.0, False),
    (1, 2.4, True),
])
def test_the_jump_allowed_is_max_speed_times_the_periods_that_passed_either_way(direction, frames, mm, stops):
    s = sup()
    assert s.check(reading(x=0.8, seq=10, t=0.010), 0.010, True) is None
    t = 0.010 + frames * 1e-3
    why = s.check(reading(x=0.8 + direction * mm * 1e-3, seq=10 + frames, t=t), t, True)
    assert (why is not None) == stops, why
    if stops:
        assert why.startswith(f"ENCODER jump of {mm:.1f} mm in {frames} frame(s) / {frames:.1f} ms"), why


def test_sway_jump():
    s = sup()
    assert s.check(reading(deg=1.0, seq=0), 0.0, True) is None
    assert s.check(reading(deg=1.2, seq=1, t=0.001), 0.001, True) is None          # 200 deg/s < 300
    assert s.check(reading(deg=1.6, seq=2, t=0.002), 0.002, True).startswith("PSD_ANGLE jump of 0.400 deg")


@pytest.mark.parametrize("x, ok", [(0.1499, False), (0.1501, True), (1.4499, True), (1.4501, False)])
def test_soft_limits(x, ok):
    why = sup().check(reading(x=x), 0.0, True)
    assert (why is None) == ok and (ok or "outside the soft limits" in why)


def test_sway_valid_and_limit():
    assert sup().check(reading(valid=False), 0.0, True) == "PSD camera reports its sway_angle not VALID"
    assert sup().check(reading(deg=19.9), 0.0, True) is None
    assert sup().check(reading(deg=-20.1), 0.0, True).startswith("sway_angle -20.10 deg beyond the limit")


def test_a_late_sync_sample_is_judged_by_the_time_that_passed():
    """On SYNC the next sample comes when the SYNC does: 2.5 mm in one frame is 2.5 m/s if it came
    1 ms later (a spoof), but only 1 m/s if the controller's SYNC came 2.5 ms late."""
    def on_sync(r):
        for smp in (r.crank_angle, r.sway_angle):
            smp.sync_driven = True
        return r

    late = sup()
    assert late.check(on_sync(reading(x=0.5, seq=0, t=0.0)), 0.0, True) is None
    assert late.check(on_sync(reading(x=0.5025, seq=1, t=0.0025)), 0.0025, True) is None
    fast = sup()
    assert fast.check(on_sync(reading(x=0.5, seq=0, t=0.0)), 0.0, True) is None
    assert fast.check(on_sync(reading(x=0.5025, seq=1, t=0.001)), 0.001, True).startswith(
        "ENCODER jump of 2.5 mm in 1 frame(s) / 1.0 ms")
    # on its own clock, the next sample number is one period later however late it arrives
    own = sup()
    assert own.check(reading(x=0.5, seq=0, t=0.0), 0.0, True) is None
    assert own.check(reading(x=0.5025, seq=1, t=0.0025), 0.0025, True).startswith(
        "ENCODER jump of 2.5 mm in 1 frame(s) / 1.0 ms")


def test_on_sync_silence_counts_from_the_first_unanswered_sync():
    r = reading(t=0.0)
    for smp in (r.crank_angle, r.sway_angle):
        smp.sync_driven = True
    assert sup().check(r, 0.050, True) is None          # the controller was late: no SYNC owed an answer
    r.crank_angle.pending.extend([0.044, 0.045])         # SYNCs went out at 44 and 45 ms, unanswered
    assert sup().check(r, 0.0489, True) is None
    assert sup().check(r, 0.0491, True).startswith("encoder silent: no answer to SYNC for 5.1 ms")
    r.crank_angle.put(r.crank_angle.value, True, 0.0495, 1)   # the answer to the first
    assert r.crank_angle.t_sample == 0.044 and list(r.crank_angle.pending) == [0.045]


def test_a_controller_that_woke_late_does_not_blame_the_rig_for_the_time_it_was_away_itself():
    r = reading(t=0.0)
    for smp in (r.crank_angle, r.sway_angle):
        smp.sync_driven = True
    r.crank_angle.pending.append(0.040)                  # a SYNC at 40 ms, then the host stopped us
    assert sup().check(r, 0.052, True).startswith("encoder silent: no answer to SYNC for 12.0 ms")
    assert sup().check(r, 0.052, True, late=0.0105) is None          # we were 10.5 ms late: 1.5 ms heard
    assert sup().check(r, 0.052, True, late=0.006).startswith("encoder silent: no answer to SYNC for 6.0 ms")
    own = reading(t=0.040)                               # a sensor on its own clock: the same rule
    assert sup().check(own, 0.0465, True, late=0.002) is None
    assert sup().check(own, 0.0465, True).startswith("encoder silent: no valid frame for 6.5 ms")


def test_the_catch_up_cycles_after_a_stall_do_not_blame_the_rig_either():
    """A load-8 bench run (2026-12-22): the host held the controller 10.9 ms and the rig 13.3 ms at
    once. The catch-up cycles that follow are each a period less late while only 0.1 ms passes: on
    their own lateness alone the third one found the encoder 'silent 6.0 ms' and stopped the run."""
    s = sup()
    r = reading(t=0.040)                                  # the last frame before the stall
    assert s.check(r, 0.0405, True, late=0.0001) is None
    for j in range(12):                                   # cycles due at 41, 42, ... ms
        now = 0.0519 + 0.0001 * j                         # the first woke 10.9 ms late
        assert s.check(r, now, True, late=now - (0.041 + 0.001 * j)) is None, j
    # the rig's frames never come again: from the controller's return it has 5 periods
    for j in range(40):
        now = 0.0531 + 0.001 * j
        reason = s.check(r, now, True, late=0.00005)
        if reason:
            break
    # the stall and its catch-up cycles (to 53.0 ms) are not counted; the 5 ms run from there
    assert reason.startswith("encoder silent: no valid frame for 5.") and "held the controller up for 12.0 ms" in reason
    assert 0.0569 < now < 0.0582


def test_rejected_frames_are_named_in_a_silence_stop():
    r = reading(t=0.0)
    r.sway_angle.rejected_since = "frames of DBC message X arrive but are rejected (7 bad_crc since the last good one)"
    r.crank_angle.t = 0.01
    assert sup().check(r, 0.0101, True).endswith("(7 bad_crc since the last good one)")


def test_answers_on_sync_are_judged_by_the_syncs_they_answer_not_by_when_they_were_read():
    """Seen on the bus: the controller stalled 5.5 ms, then read two answers 0.34 ms apart whose
    SYNCs went out 5.6 ms apart; the trolley moved 2 mm between them at 0.36 m/s. Plausible."""
    s = sup()
    r = reading(x=0.5, seq=0, t=0.0)
    r.crank_angle.t_sample = r.sway_angle.t_sample = 0.0
    assert s.check(r, 0.0, True) is None
    r2 = reading(x=0.502, seq=1, t=0.00034)
    r2.crank_angle.t_sample = r2.sway_angle.t_sample = 0.0056
    assert s.check(r2, 0.00034, True) is None


def test_a_counter_stepped_by_a_spoofer_buys_no_travel():
    """Issue 18.8: a spoofed sample 20 mm on with its counter stepped by 100, arriving 1 ms after the
    last one. The counter would allow 100 ms of travel (200 mm at max_trolley_speed); the arrivals
    show 1 ms, plus at most the sensor timeout (5 ms) on the way: 12 mm."""
    s = sup()
    assert s.check(reading(x=0.5, seq=10, t=0.010), 0.010, True) is None
    why = s.check(reading(x=0.52, seq=110, t=0.011), 0.011, True)
    assert why is not None and why.startswith("ENCODER jump of 20.0 mm in 100 frame(s) / 6.0 ms"), why


def test_frames_really_lost_allow_the_travel_of_the_time_they_took():
    """99 frames lost on the bus: the next one comes 100 ms later, the trolley 40 mm on at 0.4 m/s."""
    s = sup()
    for k in range(20):
        assert s.check(reading(x=0.5 + 0.0004 * k, seq=k, t=k * 1e-3), k * 1e-3, True) is None
    assert s.check(reading(x=0.5 + 0.0004 * 119, seq=119, t=0.119), 0.119, True) is None


def quantised(x: float, rad_per_count: float = 5e-5) -> float:
    """The trolley position an encoder of that resolution reports (the slack is sized for 5e-5 rad)."""
    return LK.position(round(q_at(x) / rad_per_count) * rad_per_count)


@pytest.mark.parametrize("accel", [5.0, 35.0])
def test_no_false_stop_on_a_chattering_trolley_read_in_bursts(accel):
    """A healthy trolley: speed reversing every 20 ms at +-accel, on a quantising encoder, read in
    bursts of 10 frames at once (a controller that woke late), on SYNC and on the sensor's own
    clock. Nothing may stop it."""
    for sync_driven in (False, True):
        s = sup()
        x, v, a = 0.6, 0.3, accel
        for k in range(2000):
            if k % 20 == 0:
                a = -a
            v += a * 1e-3
            x += v * 1e-3
            t_read = (k // 10 + 1) * 0.010            # read 10 at a time
            r = reading(x=quantised(x), seq=k, t=t_read)
            r.crank_angle.t_sample = r.sway_angle.t_sample = (k * 1e-3 if sync_driven else t_read)
            r.crank_angle.sync_driven = r.sway_angle.sync_driven = sync_driven
            assert s.check(r, t_read, True, late=0.010) is None, (k, sync_driven)
