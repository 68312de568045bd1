"""`dry_run` against a scripted device set (no bus, no processes): what it prints and returns."""
import math
import time

from drivers.device import DriveState, Reading
from hil.config import load_config
from hil.process.bringup import dry_run

Q_AT_0_3_M = math.radians(5.328)      # the crank angle that puts the trolley at 0.3 m (eq. 12)


class ScriptedDevices:
    """Samples every cycle, except while `gap(t)` is true (t since start): then nothing arrives."""

    devices: list = []                 # no backends of its own to report a start-up of

    def __init__(self, gap=lambda t: False, sway=0.0):
        self.gap, self.r, self.t0, self.commands, self.stopped = gap, Reading(), None, [], False
        self.sway = sway
        self.r.drive_state = DriveState.DISABLED

    def start(self, deadline):
        self.t0 = time.monotonic()

    def poll(self, now):
        if not self.gap(now - self.t0):
            seq = self.r.crank_angle.seq + 1
            self.r.crank_angle.put(Q_AT_0_3_M, True, now, seq)
            self.r.sway_angle.put(self.sway, True, now, seq)

    def command(self, cmd):
        self.commands.append(cmd)

    def read(self, now):
        return self.r

    def stop(self):
        self.stopped = True


def test_a_clean_dry_run_exits_0_and_only_ever_sends_disable():
    out, dev = [], ScriptedDevices()
    assert dry_run(load_config(), dev, 0.3, out=out.append) == 0
    assert dev.stopped and dev.commands and all(not c.enable for c in dev.commands)
    assert out[-1].endswith("supervisor at the end: ok") and not any("objected" in s for s in out)


def test_a_node_silent_for_a_moment_is_reported_at_the_end_even_after_it_recovered():
    exp = load_config()
    out, dev = [], ScriptedDevices(gap=lambda t: 0.10 < t < 0.25)     # 150 ms, past the sensor timeout
    assert dry_run(exp, dev, 0.5, out=out.append) == 3
    assert out[-2].endswith("supervisor at the end: ok")     # recovered by the end ...
    first = out[-1]                                          # ... and still reported
    assert first.startswith("dry-run: the supervisor objected in ") and "encoder silent" in first
    t_first = float(first.split("first at t=")[1].split(" s")[0])
    assert 0.10 + exp.safety.sensor_timeout_periods * exp.dt - 0.01 < t_first < 0.25, first


def test_a_sway_angle_at_rest_no_hanging_load_can_show_is_warned_about_as_a_unit_or_scale_error():
    exp = load_config()
    out, dev = [], ScriptedDevices(sway=math.radians(0.3) * 57.3)     # 0.3 deg read as if degrees were radians
    dry_run(exp, dev, 0.8, out=out.append)
    warn = [s for s in out if "WARNING" in s]
    assert len(warn) == 1 and "sway_angle +17.19 deg at rest" in warn[0] and "scale" in warn[0]
    out, dev = [], ScriptedDevices(sway=math.radians(0.3))
    dry_run(exp, dev, 0.8, out=out.append)
    assert not any("WARNING" in s for s in out)
