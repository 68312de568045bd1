"""The rig in real time with SYNC (virtual_rig/process.py), in-process: a SYNC is answered with the
plant as it was when the SYNC came, also when the rig gets to it late (a starved host)."""
import math
import time
from pathlib import Path

import can
import pytest

from hil.config import load_config
from virtual_rig.nodes import DbcPsdNode
from virtual_rig.process import RigProcess, RigRunConfig

LAB = Path(__file__).resolve().parents[2] / "examples" / "lab.toml"


class _Quiet(can.BusABC):
    """Takes every frame, delivers none."""

    def __init__(self):
        super().__init__(channel="quiet")

    def send(self, msg, timeout=None):
        pass

    def _recv_internal(self, timeout):
        return None, False


@pytest.fixture
def swinging_rig():
    """A rig whose load swings freely from 2 deg (drive disabled, trolley on its brake)."""
    exp = load_config(LAB, {"rig": {"initial_sway": math.radians(2.0)}}).rig_process()
    assert exp.device.sync.enabled, "examples/lab.toml runs on SYNC"
    bus = _Quiet()
    rig = RigProcess(exp, RigRunConfig(), bus)
    rig.t_enable = rig._t_plant = time.monotonic()   # the plant runs from here
    yield rig
    bus.shutdown()


def answer_syncs(rig: RigProcess, delay_s: float, n: int = 20, period: float = 0.001) -> list[tuple[float, float]]:
    """SYNCs every `period` on the bus's clock, each processed `delay_s` after it came: the plant's
    (time, sway angle) at each answer."""
    while True:                                          # one instant on both clocks
        a, t0_wall, b = time.monotonic(), time.time(), time.monotonic()
        if b - a < 50e-6:
            break
    t0_mono = (a + b) / 2
    rig.t_enable = rig._t_plant = t0_mono
    out = []
    for k in range(1, n + 1):
        sync = can.Message(arbitration_id=rig.sync_id, data=b"", is_extended_id=False,
                           timestamp=t0_wall + k * period)
        rig._take(sync, t0_mono + k * period + delay_s)
        out.append((rig.plant.state.t, rig.plant.state.theta))
    return out


@pytest.mark.parametrize("delay_ms", [0.0, 20.0])
def test_each_sync_is_answered_with_the_plant_at_the_time_the_sync_came(swinging_rig, delay_ms):
    rig = swinging_rig
    got = answer_syncs(rig, delay_ms * 1e-3)
    times = [t for t, _ in got]
    # the plant advanced one SYNC period per SYNC, not by the processing delay: 20 ms late, the
    # first answer would be 21 ms into the swing
    for k, t in enumerate(times, start=1):
        assert t == pytest.approx(k * 1e-3, abs=1.5e-3), (k, times)
    # and the sway is the free pendulum's at that time: theta0 cos(w t), w^2 ~ g/l (the trolley is held)
    cfg = rig.exp.rig
    w = math.sqrt(cfg.gravity / cfg.rope_length)
    for t, th in got:
        assert th == pytest.approx(math.radians(2.0) * math.cos(w * t), abs=1e-5)


def test_a_sync_with_no_or_an_implausible_timestamp_is_taken_when_it_is_read(swinging_rig):
    rig = swinging_rig
    t = rig._t_plant + 0.004
    for ts in (0.0, float("nan"), time.time() + 5.0, time.time() - 5.0):
        msg = can.Message(arbitration_id=rig.sync_id, data=b"", is_extended_id=False, timestamp=ts)
        assert rig.arrival(msg, t) == t, ts


def test_a_rig_nobody_enabled_keeps_its_plant_at_rest_in_real_time():
    """Protocol v1 in real time, 0.3 s with no DRIVE_CMD at all: the load hangs at its initial 2 deg
    and the trolley where it started; scenario time has not begun (it counts from the first ENABLE)."""
    exp = load_config(Path(__file__).with_name("no_realtime.toml"),
                      {"rig": {"initial_sway": math.radians(2.0)}}).rig_process()
    assert not exp.device.sync.enabled
    bus = _Quiet()
    rig = RigProcess(exp, RigRunConfig(duration=0.3), bus)
    x0 = rig.plant.trolley_position
    try:
        summary = rig.run()
    finally:
        bus.shutdown()
    assert summary["encoder_frames"] >= 100      # its loop ran, sending ENCODER frames at 1 kHz
    assert rig.steps == 0 and rig.plant.state.t == 0.0
    assert rig.plant.state.theta == math.radians(2.0) and rig.plant.trolley_position == x0


class _Recording(_Quiet):
    """Keeps every frame sent, delivers none."""

    def __init__(self):
        super().__init__()
        self.sent: list[can.Message] = []

    def send(self, msg, timeout=None):
        self.sent.append(msg)


def test_a_camera_on_its_own_clock_sends_every_period_of_a_rig_stall_each_with_its_own_motion():
    """A real camera on its own clock does not stop when the rig's host does: after a 30 ms stall
    the emulated one sends the 30 samples it owes, counters in order, each with one period's
    motion. (One frame carrying the stall's motion was a false plausibility stop: "PSD_ANGLE
    jump of 0.587 deg in 1 frame(s)", seen in a host-lane run.)"""
    theta0 = math.radians(2.0)
    exp = load_config(LAB, {"rig": {"initial_sway": theta0}}).rig_process()
    bus = _Recording()
    rig = RigProcess(exp, RigRunConfig(), bus)
    cam = next(n for n in rig.nodes if isinstance(n, DbcPsdNode))
    assert cam.own_clock and cam.period == pytest.approx(0.001) and rig._period == pytest.approx(0.001)
    t0 = time.monotonic()
    rig.t_enable = rig._t_plant = t0
    for k in range(1, 401):                     # a quarter swing: the load at its fastest
        rig._advance_to(t0 + k * 0.001)
    bus.sent.clear()
    for k in list(range(401, 421)) + [450] + list(range(451, 461)):     # held up from 420 to 450 ms
        rig._advance_to(t0 + k * 0.001)
    bus.shutdown()
    m = cam.map
    frames = [bytes(f.data) for f in bus.sent if f.arbitration_id == m.can_id
              and (m.mux is None or m.mux.raw(bytes(f.data)) in m.mux_ids)]
    assert 58 <= len(frames) <= 61, len(frames)
    wrap = 1 << m.counter.length
    counters = [m.counter.raw(d) for d in frames]
    assert all((b - a) % wrap == 1 for a, b in zip(counters, counters[1:])), counters
    # a free swing moves at most theta0 sqrt(g / l) (the trolley is on its brake): per period, plus
    # the camera's quantisation; the stall's 30 ms of motion in one frame would be ~30 times that
    angles = [m.sway_of(d) for d in frames]
    step = theta0 * math.sqrt(9.81 / exp.rig.rope_length) * 0.001
    assert max(abs(b - a) for a, b in zip(angles, angles[1:])) < 1.5 * step + 2 * exp.psd.resolution
    assert abs(angles[-1] - angles[0]) > 10 * step            # and it did swing meanwhile
