"""The safety supervisor through the protocol v1 backend, without processes: frames are fed to the
real device backend through the codec, and each check must stop the run with a reason that names it.
(tests/hil/process/test_supervisor_pure.py checks the supervisor on hand-made Readings.)"""
import math

import can
import pytest

from controller.linkage import Linkage
from drivers.device import open_devices
from drivers.protocol_v1.codec import Codec, EncoderStatus, PsdStatus, RigState
from hil.config import load_config
from hil.process.control import ControlProcess, ControlRunConfig, StopRun

ENABLED = int(EncoderStatus.DRIVE_ENABLED)


class Rig:
    """Plays the rig: encodes frames with its own codec and hands them to the controller's link."""

    def __init__(self, proc: ControlProcess):
        self.proc, self.devices = proc, proc.devices
        self.codec = Codec(proc.exp.protocol)
        n = proc.exp.controller.nominal
        self.rad_per_count = proc.exp.encoder.rad_per_count
        self.linkage = Linkage(n.l1, n.l2)
        self.t = 0.0

    def _feed(self, enc, now=None):
        cid, data = enc
        self.devices.handle(can.Message(arbitration_id=cid, data=data, is_extended_id=False), self.t if now is None else now)

    def counts_at(self, x: float) -> int:
        lo, hi = -1.5, 1.5          # bisection on eq. (12): x is monotonic in q
        for _ in range(80):
            mid = (lo + hi) / 2
            lo, hi = (mid, hi) if self.linkage.position(mid) < x else (lo, mid)
        return round(lo / self.rad_per_count)

    def encoder(self, x: float, status: int = ENABLED, counts: int | None = None):
        self._feed(self.codec.encode_encoder(self.counts_at(x) if counts is None else counts, status, 0))

    def psd(self, deg: float, status: int = int(PsdStatus.VALID)):
        self._feed(self.codec.encode_psd(round(math.radians(deg) * 1e6), status))

    def status(self, state=RigState.ENABLED, fault=0):
        self._feed(self.codec.encode_rig_status(int(state), fault, 0.0, 0))

    def cycle(self, x=0.5, deg=0.0, dt=0.001, **kw):
        self.t += dt
        self.encoder(x, **kw)
        self.psd(deg)


def make(toml: str = "", lockstep: bool = False, x0: float = 0.5, deg0: float = 0.0, counts0: int | None = None):
    """A controller in RUNNING whose drivers have seen one status and one cycle of frames (at x0, deg0)."""
    import tempfile
    from pathlib import Path
    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / "c.toml"
        p.write_text(toml)
        exp = load_config(p)
    proc = ControlProcess(exp, ControlRunConfig(case=5, lockstep=lockstep),
                          open_devices(can.Bus(interface="virtual"), exp, lockstep))
    proc.k = 0          # as in RUNNING, after the first cycle
    rig = Rig(proc)
    rig.status()
    rig.cycle(x=x0, deg=deg0, counts=counts0)
    return proc, rig


def check(proc, rig, running=True):
    proc._check(rig.t, running=running)


def stops(proc, rig, match: str):
    with pytest.raises(StopRun, match=match):
        check(proc, rig)


def test_a_healthy_rig_passes():
    proc, rig = make()
    for _ in range(20):
        rig.cycle(x=0.5 + 0.0001 * _)
        check(proc, rig)


@pytest.mark.parametrize("x, ok", [(0.1499, False), (0.1501, True), (1.4499, True), (1.4501, False)])
def test_both_soft_limits(x, ok):
    proc, rig = make(x0=x)
    if ok:
        check(proc, rig)
    else:
        stops(proc, rig, "outside the soft limits")


def test_soft_limit_uses_the_configured_linkage_not_the_default():
    lk = Linkage(0.77, 0.85)
    q = math.asin((1.46 ** 2 + lk.l1 ** 2 - lk.l2 ** 2) / (2 * 1.46 * lk.l1))   # eq. (12) solved for q
    counts = round(q / (2 * math.pi / (16384 * 50)))                           # 1.46 m with l2 = 0.85 m
    assert Linkage().position(counts * 2 * math.pi / (16384 * 50)) < 1.45    # ... but not with the default 0.8 m
    proc, rig = make("[controller.nominal]\nl1 = 0.77\nl2 = 0.85\n", counts0=counts)
    stops(proc, rig, r"trolley_position 1\.46")


def test_psd_silent_while_the_encoder_is_fresh():
    proc, rig = make()
    for _ in range(5):
        rig.t += 0.001
        rig.encoder(0.5)
        check(proc, rig)
    rig.t += 0.0015
    rig.encoder(0.5)
    stops(proc, rig, "PSD camera silent")


def test_encoder_silent_while_the_psd_is_fresh():
    proc, rig = make()
    for _ in range(6):
        rig.t += 0.001
        rig.psd(0.0)
    stops(proc, rig, "encoder silent")


def test_drive_dropping_out_of_enabled_mid_run():
    proc, rig = make()
    rig.cycle(status=0)
    stops(proc, rig, "drive disabled during the run")
    check(proc, rig, running=False)                    # before the run this is expected


@pytest.mark.parametrize("status, match", [(int(PsdStatus.OUT_OF_RANGE), "out of range"), (0, "not VALID")])
def test_psd_out_of_range_or_invalid(status, match):
    proc, rig = make()
    rig.t += 0.001
    rig.encoder(0.5)
    rig.psd(0.0, status=status)
    stops(proc, rig, match)


def test_rig_fault_names_its_code():
    proc, rig = make()
    rig.status(RigState.FAULT, 4)
    rig.cycle(status=int(EncoderStatus.FAULT))
    stops(proc, rig, r"FAULT \(COUNTER_CONFLICT\)")


def test_a_rig_status_fault_alone_stops_the_run():
    """RIG_STATUS says FAULT while the last ENCODER frame still shows the drive enabled (the status
    came first): the run stops on the status, it does not wait for the encoder to agree."""
    proc, rig = make()
    rig.status(RigState.FAULT, 4)
    rig.cycle()
    stops(proc, rig, r"FAULT \(COUNTER_CONFLICT\)")


def test_sway_limit():
    proc, rig = make(deg0=19.95)
    check(proc, rig)
    rig.cycle(deg=20.05)
    stops(proc, rig, "sway_angle 20.05 deg beyond")


def test_spoofed_encoder_jump_stops_the_run():
    """+0.21 m in one frame (210 m/s): the issue's attack."""
    proc, rig = make()
    rig.cycle(x=0.5)
    check(proc, rig)
    rig.cycle(x=0.71)
    stops(proc, rig, "ENCODER jump of 210.0 mm in 1 frame")


def test_encoder_moving_at_plausible_speed_after_lost_frames_passes():
    proc, rig = make()
    rig.cycle(x=0.5)
    for _ in range(9):                                 # 9 frames lost: their counters are skipped
        rig.codec.encode_encoder(0, ENABLED, 0)
    rig.cycle(x=0.5 + 1.5 * 0.010)                     # 1.5 m/s over 10 frames
    check(proc, rig)


def test_sway_angle_jump_stops_the_run():
    proc, rig = make()
    rig.cycle(deg=1.0)
    check(proc, rig)                                   # the loop checks every cycle
    rig.cycle(deg=3.0)                                 # 2 deg in 1 ms = 2000 deg/s
    stops(proc, rig, "PSD_ANGLE jump")


def test_replayed_rig_frame_stops_the_run():
    proc, rig = make()
    old = rig.codec.encode_encoder(rig.counts_at(0.5), ENABLED, 0)
    for _ in range(50):
        rig.cycle()
    check(proc, rig)
    rig._feed(old)
    stops(proc, rig, "out of sequence .*replayed frame")


def test_a_restarted_rig_stops_the_run():
    proc, rig = make()
    for _ in range(50):
        rig.cycle()
    rig.codec = Codec(proc.exp.protocol)              # counters from 0 again
    rig.cycle()
    stops(proc, rig, "restarted")


def test_a_second_sender_on_drive_cmd_stops_the_run():
    proc, rig = make()
    cid, data = Codec().encode_drive_cmd(30.0, 1, 0)
    proc.devices.handle(can.Message(arbitration_id=cid, data=data, is_extended_id=False), rig.t)
    stops(proc, rig, "second sender on DRIVE_CMD 0x110")


def test_signal_and_recording_failure_stop():
    proc, rig = make()
    proc.recording_error = "writing the CSVs: OSError: [Errno 28] No space left on device"
    stops(proc, rig, "recording failed: .*No space left")
    proc.recording_error = None
    proc.stop_signal = "SIGTERM"
    stops(proc, rig, "stopped by SIGTERM")


@pytest.mark.parametrize("toml, field", [
    ("[safety]\nsensor_timeout_periods = inf\n", "sensor_timeout_periods"),
    ("[safety]\nposition_min = -5.0\nposition_max = 50.0\n", "position_min/position_max"),
    ("[safety]\nsway_limit_deg = nan\n", "sway_limit_deg"),
    ("[safety]\nmax_trolley_speed = 0.0\n", "max_trolley_speed"),
])
def test_impossible_safety_values_are_refused_at_load(toml, field):
    from controller.errors import ConfigError
    with pytest.raises(ConfigError, match=field):
        make(toml)
