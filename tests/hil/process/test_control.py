"""End to end over the bus: `hil control` against `hil rig`, in lockstep and in real time,
and every safety stop triggered for real. The recording is checked from the run folder."""
import datetime
import json
import re
import shutil
import signal
import time
from pathlib import Path

import can
import numpy as np
import pytest

from drivers.protocol_v1.codec import DriveFlags, ProtocolConfig
from hil.config import load_config
from hil.offline.report import read_csv
from hil.offline.simulate import run_offline
from runtime.row import PHASES
from tests.conftest import progress_time

PROTO = ProtocolConfig()
# This shared, noisy 2-core VM stalls a process for a few ms now and then, and for 20-140 ms a
# few times an hour even at SCHED_FIFO (measured: docs/performance.md). The real-time runs allow
# 250 periods of sensor silence and a 300 ms drive watchdog, so they test control and the
# supervisor, not the host; the supervisor's reaction to silence is measured against that limit.
TIMEOUT_PERIODS = 250   # 250 ms: a loaded 2-core CI host starved a process for 101 ms (the default is 5 periods)
TOLERANT = f"[safety]\nsensor_timeout_periods = {TIMEOUT_PERIODS}.0\n"
RIG_WATCHDOG = ("--watchdog-ms", "300")
# Real time against lockstep, the arrival sway: on `paper`'s sticking rail a late correction leaves
# the load swinging about a stuck trolley (below breakaway the anti-sway terms cannot move it), so
# the sway follows the host. CiA 402, case 5: quiet host 0.019-0.031 deg, one busy process
# 0.042-0.047, once in CI 0.100 (offline 0.022); with the anti-sway term off it is 3.9 deg.
SWAY_TOLERANCE_DEG = 0.15
STALL_LIMIT_MS = 60.0     # host_starvation
P99_LIMIT_MS = 10.0       # host_starvation


def host_starvation(res, limit_ms: float = STALL_LIMIT_MS) -> str | None:
    """Why this real-time run measured the host rather than the controller, else None. A loop the
    host stopped for tens of ms (measured: 107 ms once in a CI run on this 2-core host) applies one
    command for that long, and a rig starved past the sensor timeout is rightly stopped as silent.
    STALL_LIMIT_MS: this kernel's fair server gives busy normal processes up to 50 ms a second on a
    CPU that real-time tasks keep busy, so a FIFO loop on a busy host is held up that long by design
    (a CI run stalled 42-62 ms in five attempts in a row). The loop copes with it: it steps on the
    time its samples span (test_realtime_a_controller_the_host_holds_up_...: three 60-80 ms stalls
    at cruise speed, 0.7 mm off offline on a quieter host). What a stall still does is the plant's: a command held
    while the trolley is slow can slow it on the sticking rail (80 ms at 1.5 s: 18 A held where
    offline sent 22 A, the trolley at 0.03 m/s against 0.1, 8 mm more overshoot)."""
    wake = res["timing"]["wake_jitter_us"]
    worst = (wake["max"] or 0.0) / 1e3
    if worst > limit_ms:
        return f"the host stalled the control loop for {worst:.0f} ms ({res['timing']['overruns']} overruns)"
    # Many shorter stalls are the same starvation: a stop-27 CI run had 47.6 ms at most but a wake-up
    # p99 of 24 ms (the fair server's 50 ms a second, every second) and 0.23 deg of arrival sway;
    # runs at p99 5.7-8 ms still met every bound.
    p99 = (wake["p99"] or 0.0) / 1e3
    if p99 > P99_LIMIT_MS:
        return f"the host held the control loop up all run: wake-up p99 {p99:.1f} ms, worst {worst:.0f} ms"
    if not res["complete"] and " silent: " in res["result"]:
        return res["result"]
    return None


def clean_realtime_run(run_once, attempts: int = 5, limit_ms: float = STALL_LIMIT_MS, pause_s: float = 5.0):
    """`run_once(tag)` -> (ctl, rig, res, data), repeated until the host leaves a run alone; returns
    the tag and what `run_once` gave. Fails when none of `attempts` is clean. Any other stop is the
    test's to judge, never a retry. (A CI run saw three stalled runs in a row, 22-65 ms, within a
    minute of a busy neighbour: the later attempts wait a little first.)"""
    seen = []
    for i in range(attempts):
        if i:
            time.sleep(pause_s)
        tag = f"try{i}"
        out = run_once(tag)
        why = host_starvation(out[2], limit_ms)
        if why is None:
            return tag, out
        seen.append(why)
    pytest.fail(f"no clean real-time run in {attempts} attempts on this host: " + "; ".join(seen))


def emulated(bus_args) -> bool:
    return bus_args[0][1] == "socketcan"


# Under emulation a lockstep step costs ~40 ms: a shorter, quicker move (0.32 m in 1.6 s, then 0.4 s
# of arrival) proves bit-identity there just as well. Table II needs the whole 15 s experiment: the host lane.
SHORT_MOVE = ("[trajectory]\nt0 = 0.2\nt_ramp_up = 0.6\nt_cruise = 0.2\nt_ramp_down = 0.6\nduration = 2.0\n")


def short_if_emulated(bus_args) -> str:
    return SHORT_MOVE if emulated(bus_args) else ""


def write(tmp_path, name, text):
    p = tmp_path / name
    p.write_text(text)
    return str(p)


def load_run(run_dir):
    res = json.loads((run_dir / "result.json").read_text())
    data = read_csv(run_dir / "timeseries.csv")
    return res, data


def check_recording_complete(run_dir, res, data):
    """Everything up to the stop is in the folder: one row per cycle, every frame in bus.log."""
    assert len(data["time"]) == res["cycles"]
    assert not np.isnan(data["current_cmd"]).any()
    timing = read_csv(run_dir / "timing.csv")
    assert len(timing["cycle"]) == res["cycles"]
    assert res["bus_log"]["complete"] and res["bus_log"]["dropped"] == 0
    frames = list(can.LogReader(str(run_dir / "bus.log")))
    assert len(frames) == res["bus_log"]["frames_written"] > 0
    return frames


def disable_commands_at_end(frames):
    """The last two DRIVE_CMDs the controller sent: QUICK_STOP then disabled, both at zero current."""
    cmds = [m for m in frames if m.arbitration_id == PROTO.drive_cmd_id and not m.is_rx]
    last = cmds[-2:]
    assert [m.data[2] for m in last] == [int(DriveFlags.QUICK_STOP), 0]
    assert all(int.from_bytes(m.data[0:2], "little", signed=True) == 0 for m in last)
    return last[0].timestamp


def run_pair(start_process, bus_args, tmp_path, tag, case=5, lockstep=True, config=None, rig_extra=(),
             ctl_extra=(), timeout=1200):
    mode = ("--lockstep",) if lockstep else ()
    cfg = ("--config", config) if config else ()
    rig = start_process("rig", *bus_args[0], *mode, *cfg, *(() if lockstep else RIG_WATCHDOG), *rig_extra)
    ctl = start_process("control", *bus_args[0], *mode, *cfg, "--case", str(case), "--run-dir",
                        str(tmp_path / tag), *ctl_extra)
    ctl.p.wait(timeout=timeout)
    ctl.stop()
    rig.stop()
    return ctl, rig


# --- lockstep ------------------------------------------------------------------

def check_provenance(run_dir, res):
    """The run can be reproduced later: versions, revision, host, and timeseries time 0 on the wall clock."""
    info = json.loads((run_dir / "run_info.json").read_text())       # written when the run started
    assert res["run_info"] == info
    assert info["versions"]["python-can"] == can.__version__ and info["versions"]["crane-hil"]
    # re-runnable as written: the console script and the flags, not hil/cli.py's path
    assert info["command"][:2] == ["hil", "control"] and info["command_line"].startswith("hil control ")
    if shutil.which("git") and (Path(__file__).resolve().parents[3] / ".git").exists():
        assert info["git_revision"] and len(info["git_revision"].split("+")[0]) == 40
    start = datetime.datetime.fromisoformat(info["wall_clock_start"])
    cycle0 = datetime.datetime.fromisoformat(res["wall_clock_cycle0"])
    written = datetime.datetime.fromtimestamp((run_dir / "result.json").stat().st_mtime, datetime.timezone.utc)
    assert start <= cycle0 <= written          # (lockstep runs faster than its own time axis)


@pytest.mark.vcan
def test_lockstep_case5_reproduces_the_offline_simulator_exactly_and_repeatably(start_process, bus_args, tmp_path):
    cfg = write(tmp_path, "c.toml", short_if_emulated(bus_args))
    ctl, _ = run_pair(start_process, bus_args, tmp_path, "a", config=cfg)
    assert ctl.p.returncode == 0, ctl.output
    res_a, data_a = load_run(tmp_path / "a")
    off = run_offline(load_config(cfg), 5)
    # Same plant, sensors, quantisation and ordering: the bus adds nothing but transport.
    # (CSV keeps 17 significant digits, so equality is exact.)
    for col in ("trolley_position", "sway_angle", "current_cmd"):
        assert np.array_equal(data_a[col], off.data[col]), col
    for k, v in off.metrics.as_dict().items():
        assert res_a["metrics"][k] == pytest.approx(v, rel=1e-12, nan_ok=True)
    frames = check_recording_complete(tmp_path / "a", res_a, data_a)
    disable_commands_at_end(frames)
    assert res_a["frames_lost"] == 0 and sum(res_a["frames_rejected"].values()) == 0
    check_provenance(tmp_path / "a", res_a)
    if emulated(bus_args):
        return   # equal to the offline run already; a second run costs minutes in a loaded VM
    ctl_b, _ = run_pair(start_process, bus_args, tmp_path, "b", config=cfg)
    res_b, _ = load_run(tmp_path / "b")
    assert res_b["metrics"] == res_a["metrics"]


@pytest.mark.vcan
def test_lockstep_stops_and_keeps_the_recording_when_the_rig_dies(start_process, bus_args, tmp_path):
    cfg = write(tmp_path, "long.toml", "[trajectory]\nduration = 600.0\n[safety]\nlockstep_timeout_s = 3.0\n")
    rig = start_process("rig", *bus_args[0], "--lockstep")
    ctl = start_process("control", *bus_args[0], "--lockstep", "--case", "5", "--run-dir", str(tmp_path / "k"),
                        "--config", cfg)
    ctl.wait_line(lambda s: (progress_time(s) or 0) >= 0.55, timeout=300)    # (t=0.50 is printed from 0.495 s)
    rig.p.kill()
    ctl.p.wait(timeout=120)
    ctl.stop()
    assert ctl.p.returncode == 3, ctl.output
    res, data = load_run(tmp_path / "k")
    assert "encoder silent" in res["result"]
    assert res["cycles"] >= 500
    disable_commands_at_end(check_recording_complete(tmp_path / "k", res, data))


def test_lockstep_injected_fault_stops_the_run(start_process, bus_args, tmp_path):
    ctl, rig = run_pair(start_process, bus_args, tmp_path, "f", rig_extra=("--inject-fault-at", "2.0"))
    assert ctl.p.returncode == 3, ctl.output
    res, data = load_run(tmp_path / "f")
    assert "rig reports FAULT (INJECTED)" in res["result"]
    # stops at the first cycle that sees the fault: the one right after t = 2 s
    assert data["time"][-1] == pytest.approx(2.0, abs=0.0025)
    check_recording_complete(tmp_path / "f", res, data)


def test_lockstep_soft_limit_stops_before_the_trolley_passes_it(start_process, bus_args, tmp_path):
    cfg = write(tmp_path, "soft.toml", "[safety]\nposition_max = 0.8\n")
    ctl, rig = run_pair(start_process, bus_args, tmp_path, "s", config=cfg)
    assert ctl.p.returncode == 3, ctl.output
    res, data = load_run(tmp_path / "s")
    assert "outside the soft limits" in res["result"]
    # one 1 ms cycle at < 0.5 m/s moves the trolley well under a millimetre past the limit
    assert data["trolley_position"].max() <= 0.8 and 0.79 < data["trolley_position"][-1]
    assert rig.summary()["last_command_flags"] == 0
    check_recording_complete(tmp_path / "s", res, data)


# --- real time -----------------------------------------------------------------

def test_realtime_case5_full_experiment_matches_lockstep_within_tolerance(start_process, bus_args, tmp_path):
    cfg = write(tmp_path, "rt.toml", TOLERANT)

    def once(tag):
        ctl, rig = run_pair(start_process, bus_args, tmp_path, tag, lockstep=False, config=cfg, timeout=120)
        return (ctl, rig, *load_run(tmp_path / tag))

    tag, (ctl, rig, res, data) = clean_realtime_run(once)
    run_dir = tmp_path / tag
    assert ctl.p.returncode == 0, ctl.output
    assert res["cycles"] == 15001
    off = run_offline(load_config(), 5).metrics
    m = res["metrics"]
    # Real time differs from lockstep only by sampling phase and up to ~1 ms of transport delay
    # (the rig samples and steps on its own clock): tolerances are a few times what that
    # changes in the paper's figures (docs/performance.md gives the measured differences).
    assert m["max_overshoot"] == pytest.approx(off.max_overshoot, abs=0.005)
    assert m["steady_state_error"] == pytest.approx(off.steady_state_error, abs=0.002)
    assert m["sway_peak_to_peak"] == pytest.approx(off.sway_peak_to_peak, abs=SWAY_TOLERANCE_DEG)
    # the current command never exceeds the drive's 30 A; every cycle at the limit is counted
    limit = load_config().controller.current_limit
    assert np.abs(data["current_cmd"]).max() <= limit
    assert res["saturated_cycles"] == np.count_nonzero(np.abs(data["current_cmd"]) >= limit - 1e-9)
    t = res["timing"]
    for key in ("median", "p99", "p99.9", "max"):
        assert t["wake_jitter_us"][key] is not None and t["wake_jitter_us"][key] >= 0
    # a command is measured when an ENCODER frame shows it applied before the next one supersedes it:
    # with two free-running 1 kHz clocks, how often depends on their phase (55-85 % seen)
    assert t["latency_us"]["measured"] > 0.4 * res["cycles"]
    timing = read_csv(run_dir / "timing.csv")
    assert np.count_nonzero(~np.isnan(timing["wake_jitter_us"])) == 15001
    # every cycle's five phases are measured, and they are parts of its compute time
    phases = np.column_stack([timing[p] for p in PHASES])
    assert not np.isnan(phases).any() and (phases >= 0).all()
    assert (phases.sum(axis=1) <= timing["compute_us"] + 1.0).all()
    assert set(t["phases_us"]) == set(PHASES) and t["phases_us"]["controller_us"]["median"] > 0
    disable_commands_at_end(check_recording_complete(run_dir, res, data))
    assert rig.summary()["last_command_flags"] == 0


def test_realtime_a_controller_the_host_holds_up_mid_travel_steps_on_the_time_its_samples_span(
        start_process, bus_args, tmp_path):
    """SIGSTOP the controller for 60 ms three times during the travel, as a busy host's fair server
    does (up to 50 ms a second on this kernel): the rig runs on, and the controller wakes to 60 ms of
    travel in one sample and then catch-up cycles with no new one. Its velocity estimate and filters
    must advance by the time its samples span (a held command while none comes). Differencing over
    the control period instead read up to 50-60x the trolley's speed after each stall and drove the
    current to its limit. (How far the run then ends from offline depends on the host as well as on
    the stalls: -11.4 to -29 mm measured against -10.7; the tracking tolerances are the clean
    real-time run's, above.)"""
    cfg = write(tmp_path, "rt.toml", TOLERANT)
    rig = start_process("rig", *bus_args[0], *RIG_WATCHDOG)
    ctl = start_process("control", *bus_args[0], "--case", "5", "--run-dir", str(tmp_path / "held"), "--config", cfg)
    # at about 2.8, 3.15 and 3.5 s, at cruise speed: at low speed the sticking rail holds a trolley
    # whose command a stall kept below breakaway, and then the run follows the host (physics, not the loop)
    ctl.wait_line(lambda s: (progress_time(s) or 0) >= 2.7, timeout=60)
    for _ in range(3):
        time.sleep(0.05)
        ctl.p.send_signal(signal.SIGSTOP)
        time.sleep(0.06)
        ctl.p.send_signal(signal.SIGCONT)
        time.sleep(0.24)
    ctl.p.wait(timeout=60)
    ctl.stop()
    rig.stop()
    assert ctl.p.returncode == 0, ctl.output
    res, data = load_run(tmp_path / "held")
    assert res["complete"], res["result"]
    assert res["timing"]["wake_jitter_us"]["max"] > 50e3          # the stalls happened
    assert res["held_cycles"] >= 3 * 20                         # and their catch-up cycles held the command
    off = run_offline(load_config(cfg), 5)
    # the estimate never exceeds the fastest the trolley moves offline by more than quantisation
    v_off = np.abs(off.data["trolley_velocity"]).max()
    assert np.abs(data["trolley_velocity"]).max() < 1.5 * v_off
    # and it still arrives: within the soft limits, settled near the target
    assert res["metrics"]["steady_state_error"] == pytest.approx(off.metrics.steady_state_error, abs=0.002)
    check_recording_complete(tmp_path / "held", res, data)


def stop_delay(frames) -> float:
    """Seconds from the last ENCODER frame received to the QUICK_STOP sent."""
    t_quick = disable_commands_at_end(frames)
    rx = [m.timestamp for m in frames if m.is_rx and m.arbitration_id == PROTO.encoder_id and m.timestamp < t_quick]
    return t_quick - rx[-1]


@pytest.mark.parametrize("how", ["kill", "sigstop"])
def test_realtime_silent_rig_stops_within_the_sensor_timeout(start_process, bus_args, tmp_path, how):
    cfg = write(tmp_path, "rt.toml", TOLERANT)
    rig = start_process("rig", *bus_args[0], *RIG_WATCHDOG)
    ctl = start_process("control", *bus_args[0], "--case", "5", "--run-dir", str(tmp_path / how), "--config", cfg)
    ctl.wait_line(lambda s: (progress_time(s) or 0) >= 1.0, timeout=60)
    if how == "kill":
        rig.p.kill()
    else:
        rig.p.send_signal(signal.SIGSTOP)
    ctl.p.wait(timeout=30)
    ctl.stop()
    if how == "sigstop":
        rig.p.send_signal(signal.SIGCONT)
        time.sleep(0.5)
        rig.stop()
        # woken up, the rig reads the QUICK_STOP and the disable that were waiting for it
        assert rig.summary()["last_command_flags"] == 0, rig.summary()
    assert ctl.p.returncode == 3, ctl.output
    res, data = load_run(tmp_path / how)
    assert res["result"].startswith(("encoder silent", "PSD camera silent")), res["result"]
    frames = check_recording_complete(tmp_path / how, res, data)
    # the timeout (TIMEOUT_PERIODS periods), plus one period to notice, plus a margin for a loaded
    # 2-core host (a CI run saw 168 ms while other jobs ran): well short of any other stop's time.
    # Below: a sample is stamped at its cycle's wake-up and bus.log stamps it when read, which a
    # host that holds the loop up between the two puts later by as much (CI saw 245.6 and 207.9 ms
    # for 250): a stall of up to STALL_LIMIT_MS off, still far from a timeout in the wrong unit or not applied.
    delay = stop_delay(frames)
    assert (TIMEOUT_PERIODS - STALL_LIMIT_MS) * 0.001 <= delay < TIMEOUT_PERIODS * 0.001 + 0.001 + 0.25, \
        (delay, res["timing"]["wake_jitter_us"])


def test_realtime_injected_fault_and_sway_limit_stop_the_run(start_process, bus_args, tmp_path):
    cfg = write(tmp_path, "rt.toml", TOLERANT)
    ctl, _ = run_pair(start_process, bus_args, tmp_path, "fault", lockstep=False, config=cfg,
                      rig_extra=("--inject-fault-at", "1.5"), timeout=60)
    assert ctl.p.returncode == 3, ctl.output
    res, data = load_run(tmp_path / "fault")
    assert "rig reports FAULT (INJECTED)" in res["result"]
    assert 1.4 < data["time"][-1] < 1.6
    check_recording_complete(tmp_path / "fault", res, data)

    cfg = write(tmp_path, "sway.toml", TOLERANT + "sway_limit_deg = 1.0\n")
    ctl, _ = run_pair(start_process, bus_args, tmp_path, "sway", lockstep=False, config=cfg, timeout=60)
    assert ctl.p.returncode == 3, ctl.output
    res, data = load_run(tmp_path / "sway")
    assert "beyond the limit" in res["result"]
    assert np.degrees(np.abs(data["sway_angle"][:-1])).max() <= 1.0
    check_recording_complete(tmp_path / "sway", res, data)


def test_realtime_junk_frames_are_rejected_counted_and_the_run_completes(start_process, bus_args, tmp_path,
                                                                            test_bus):
    cfg = write(tmp_path, "rt.toml", TOLERANT + "[trajectory]\nduration = 6.0\n")
    rig = start_process("rig", *bus_args[0], "--config", cfg, *RIG_WATCHDOG)
    ctl = start_process("control", *bus_args[0], "--case", "5", "--run-dir", str(tmp_path / "j"), "--config", cfg)
    ctl.wait_line(lambda s: (progress_time(s) or 0) >= 0.5, timeout=60)
    sent = {"bad_crc": 0, "wrong_length": 0}
    while ctl.p.poll() is None and sent["bad_crc"] < 400:
        test_bus.send(can.Message(arbitration_id=PROTO.encoder_id, data=bytes(8), is_extended_id=False))
        sent["bad_crc"] += 1          # all-zero payload: CRC 0x00 does not match
        test_bus.send(can.Message(arbitration_id=PROTO.psd_angle_id, data=bytes(3), is_extended_id=False))
        sent["wrong_length"] += 1
        test_bus.send(can.Message(arbitration_id=0x7AB, data=b"junk", is_extended_id=False))
        time.sleep(0.005)
    ctl.p.wait(timeout=60)
    ctl.stop()
    rig.stop()
    assert ctl.p.returncode == 0, ctl.output
    res, data = load_run(tmp_path / "j")
    assert res["frames_rejected"]["bad_crc"] == sent["bad_crc"]
    assert res["frames_rejected"]["wrong_length"] == sent["wrong_length"]
    check_recording_complete(tmp_path / "j", res, data)


def test_sigterm_disables_the_drive_and_keeps_the_recording(start_process, bus_args, tmp_path):
    cfg = write(tmp_path, "rt.toml", TOLERANT)
    rig = start_process("rig", *bus_args[0], *RIG_WATCHDOG)
    ctl = start_process("control", *bus_args[0], "--case", "5", "--run-dir", str(tmp_path / "t"), "--config", cfg)
    ctl.wait_line(lambda s: (progress_time(s) or 0) >= 1.0, timeout=60)
    ctl.p.send_signal(signal.SIGTERM)
    ctl.p.wait(timeout=30)
    ctl.stop()
    rig.stop()
    assert ctl.p.returncode == 128 + signal.SIGTERM, ctl.output
    res, data = load_run(tmp_path / "t")
    assert res["result"] == "stopped by SIGTERM"
    disable_commands_at_end(check_recording_complete(tmp_path / "t", res, data))
    assert rig.summary()["last_command_flags"] == 0 and rig.summary()["state_at_exit"] == "DISABLED"


SLOW_RT = """control_rate_hz = 200.0
[encoder]
rate_hz = 200.0
[psd]
rate_hz = 200.0
[safety]
sensor_timeout_periods = 60.0
[trajectory]
duration = 6.0
[realtime]
sched_priority = 0
lock_memory = false
"""


@pytest.mark.vcan
def test_realtime_at_200_hz_on_every_bus_also_under_emulation(start_process, bus_args, tmp_path):
    """Real time over SocketCAN too, where SocketCAN exists (the VM lane, 5-10x slower Python): at
    200 Hz an emulated machine mostly keeps up, so this checks behaviour (every cycle, the trolley
    carried to its target, the final QUICK_STOP/disable, the recording), not timing."""
    cfg = write(tmp_path, "slow.toml", SLOW_RT)
    ctl, rig = run_pair(start_process, bus_args, tmp_path, "slow", lockstep=False, config=cfg,
                        rig_extra=("--watchdog-ms", "2000"), timeout=300)
    res, data = load_run(tmp_path / "slow")
    s = rig.summary()
    if ctl.p.returncode == 3 and bus_args[0][1] == "socketcan":
        # An emulated machine under load can starve both processes for seconds (measured at load 4:
        # wake-up lateness median 118 ms, p99 2.2 s at 200 Hz). Then the run must stop *safely*:
        # the host's lateness explains it, the drive is left disabled, nothing recorded is lost.
        if res["cycles"] == 0:
            # stopped in start-up: only a start-up timeout may explain it (seen in 2 of 3 VM runs
            # on 2026-12-19 at 200 Hz under emulation)
            assert re.search(r"within .* s|after the ENABLE command", res["result"]), res["result"]
        else:
            assert (res["timing"]["wake_jitter_us"]["median"] or 0.0) > 5000, res["result"]
        disable_commands_at_end(check_recording_complete(tmp_path / "slow", res, data))
        assert s["last_command_flags"] == 0 and s["state_at_exit"] in ("DISABLED", "FAULT")
        return
    assert ctl.p.returncode == 0, ctl.output
    assert res["cycles"] == 1201
    exp = load_config(tmp_path / "slow.toml")
    start, end = exp.trajectory.start_position, exp.trajectory.end_position
    # carried most of the way (on this host within 1 cm of the offline run; an emulated, loaded
    # machine adds periods of delay, which the controller pays for in tracking, not in safety)
    assert (data["trolley_position"][-1] - start) > 0.8 * (end - start)
    assert np.degrees(np.abs(data["sway_angle"])).max() < exp.safety.sway_limit_deg
    disable_commands_at_end(check_recording_complete(tmp_path / "slow", res, data))
    assert s["last_command_flags"] == 0 and s["state_at_exit"] == "DISABLED"


def _rss_kb(pid: int) -> int:
    for line in open(f"/proc/{pid}/status"):
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    return 0


def test_controller_memory_stays_flat_over_a_long_run(start_process, bus_args, tmp_path):
    """A 60 s experiment in lockstep: the controller's memory at 15 s and at 55 s of experiment time
    is the same within 2 MB (its rows are preallocated; recording and telemetry queues are bounded
    and drained)."""
    cfg = write(tmp_path, "long.toml", "[trajectory]\nduration = 60.0\n")
    rig = start_process("rig", *bus_args[0], "--lockstep", "--config", cfg, "--no-telemetry")
    ctl = start_process("control", *bus_args[0], "--lockstep", "--config", cfg, "--case", "5",
                        "--run-dir", str(tmp_path / "long"))
    ctl.wait_line(lambda s: (progress_time(s) or 0) >= 15.0, timeout=300)
    early = _rss_kb(ctl.p.pid)
    ctl.wait_line(lambda s: (progress_time(s) or 0) >= 55.0, timeout=300)
    late = _rss_kb(ctl.p.pid)
    ctl.p.wait(timeout=120)
    ctl.stop()
    rig.stop()
    assert ctl.p.returncode == 0, ctl.output
    print(f"FIGURE controller memory: VmRSS {early} kB at 15 s, {late} kB at 55 s")
    assert late - early < 2048, (early, late)


@pytest.mark.parametrize("case", [6, 7])
def test_lockstep_cases_beyond_the_paper_are_the_offline_run_bit_for_bit(start_process, host_bus_args, tmp_path, case):
    """A case added through the registry alone runs over the bus like the paper's."""
    cfg = write(tmp_path, "c.toml", "[trajectory]\nduration = 6.0\n")
    ctl, _ = run_pair(start_process, [host_bus_args[0]], tmp_path, "c", case=case, config=cfg)
    assert ctl.p.returncode == 0, ctl.output
    res, data = load_run(tmp_path / "c")
    off = run_offline(load_config(cfg), case)
    for col in ("trolley_position", "sway_angle", "current_cmd"):
        assert np.array_equal(data[col], off.data[col]), col


def test_lockstep_with_camera_latency_is_the_offline_run_bit_for_bit(start_process, host_bus_args, tmp_path):
    cfg = write(tmp_path, "c.toml", "[trajectory]\nduration = 6.0\n[psd]\nlatency_s = 0.003\n")
    ctl, _ = run_pair(start_process, [host_bus_args[0]], tmp_path, "lat", config=cfg)
    assert ctl.p.returncode == 0, ctl.output
    res, data = load_run(tmp_path / "lat")
    off = run_offline(load_config(cfg), 5)
    for col in ("trolley_position", "sway_angle", "current_cmd"):
        assert np.array_equal(data[col], off.data[col]), col
