"""`dry_run` against a scripted device set (no bus, no processes): what it prints and returns."""
import math
import time

from drivers.device import DriveState, Reading
from hil.config import load_config
from hil.process.bringup import dry_run

Q_AT_0_3_M = math.radians(5.328)      # the crank angle that puts the trolley at 0.3 m (eq. 12)


class ScriptedDevices:
    """Samples every cycle, except while `gap(t)` is true (t since start): then nothing arrives."""

    def __init__(self, gap=lambda t: False):
        self.gap, self.r, self.t0, self.commands, self.stopped = gap, Reading(), None, [], False
        self.r.drive_state = DriveState.DISABLED

    def start(self, deadline):
        self.t0 = time.monotonic()

    def poll(self, now):
        if not self.gap(now - self.t0):
            seq = self.r.crank_angle.seq + 1
            self.r.crank_angle.put(Q_AT_0_3_M, True, now, seq)
            self.r.sway_angle.put(0.0, True, now, seq)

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
