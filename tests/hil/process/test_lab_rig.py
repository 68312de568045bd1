"""The CiA 402 drive + DBC sensor path end to end: `hil control` against `hil rig` emulating the
devices examples/lab.toml names, across processes, in lockstep and in real time."""
import numpy as np
import pytest

from hil.config import load_config
from hil.offline.simulate import run_offline
from tests.drivers.test_dbc_sensor import LAB
from tests.hil.process.test_control import (SWAY_TOLERANCE_DEG, TOLERANT, check_recording_complete, emulated, load_run,
                                            run_pair, short_if_emulated, clean_realtime_run, write)

# the lab file, with a heartbeat limit a loaded machine (or the emulating VM) cannot trip by starving a process
LAB_TEXT = LAB.read_text().replace('file = "lab_psd.dbc"', f'file = "{LAB.parent / "lab_psd.dbc"}"')
SLOW_OK = LAB_TEXT.replace("heartbeat_timeout_ms = 250.0", "heartbeat_timeout_ms = 3000.0")


def lab(tmp_path, text=SLOW_OK, extra="") -> str:
    return write(tmp_path, "lab.toml", text + "\n" + extra)


@pytest.mark.vcan
def test_lockstep_case5_through_cia402_and_dbc_is_the_offline_run_bit_for_bit(start_process, bus_args, tmp_path):
    cfg = lab(tmp_path, extra=short_if_emulated(bus_args))
    ctl, rig = run_pair(start_process, bus_args, tmp_path, "lab", config=cfg)
    res, data = load_run(tmp_path / "lab")
    assert ctl.p.returncode == 0 and res["complete"], ctl.output
    off = run_offline(load_config(cfg), 5)
    for col, v in off.data.items():
        assert np.array_equal(data[col], v), col
    dev = res["devices"]
    assert dev["cia402"]["mode"] == "CYCLIC_SYNC_TORQUE" and dev["cia402"]["heartbeats"] > 0
    assert dev["dbc"]["frames_accepted"] >= res["cycles"] and sum(res["frames_rejected"].values()) == 0
    frames = check_recording_complete(tmp_path / "lab", res, data)
    syncs = [f for f in frames if f.arbitration_id == 0x080 and not f.is_rx]
    assert len(syncs) >= res["cycles"]
    s = rig.summary()
    node = s["devices"]["Cia402Node"]
    assert node["nmt_state"] == "OPERATIONAL"
    # the drive took every frame and watched the controller's heartbeat all along (a lockstep rig once
    # failed on each heartbeat's arrival time and latched a false heartbeat loss when one got through)
    assert node["frames_rejected"]["error"] == 0 and node["consumer_heartbeat_timeouts"] == 0, node
    assert node["t_master_heartbeat"] is not None
    assert s["plant_steps"] - s["ramp_steps"] == res["cycles"]       # then the quick stop's ramp, on its SYNCs
    if emulated(bus_args):
        return
    # ... and protocol v1's offline run agrees within the tolerances of the lockstep tests
    v1 = run_offline(load_config(None), 5).metrics
    m = res["metrics"]
    assert abs(m["max_overshoot"] - v1.max_overshoot) < 0.005 and abs(m["steady_state_error"] - v1.steady_state_error) < 0.002
    assert abs(m["sway_peak_to_peak"] - v1.sway_peak_to_peak) < 0.05
    print(f"FIGURE lab lockstep case 5: overshoot {m['max_overshoot']:.5f} m, SSE {m['steady_state_error']:.6f} m, "
          f"sway p-p {m['sway_peak_to_peak']:.4f} deg (v1 offline {v1.max_overshoot:.5f} / {v1.steady_state_error:.6f} "
          f"/ {v1.sway_peak_to_peak:.4f})")


def test_injected_drive_fault_is_an_emcy_in_the_stop_reason_and_fault_reset_clears_it(start_process, bus_args, tmp_path):
    cfg = lab(tmp_path)
    rig = start_process("rig", *bus_args[0], "--lockstep", "--config", cfg, "--inject-fault-at", "0.3")
    ctl = start_process("control", *bus_args[0], "--lockstep", "--config", cfg, "--case", "5",
                        "--run-dir", str(tmp_path / "a"))
    ctl.p.wait(timeout=600)
    res, data = load_run(tmp_path / "a")
    assert not res["complete"] and "rig reports FAULT (EMCY 0xFF02 (fault injected by the operator))" in res["result"]
    assert 0.29 <= data["time"][-1] <= 0.31
    check_recording_complete(tmp_path / "a", res, data)
    again = start_process("control", *bus_args[0], "--lockstep", "--config", cfg, "--case", "5",
                          "--run-dir", str(tmp_path / "b"))
    again.p.wait(timeout=600)
    assert "in FAULT before the run" in load_run(tmp_path / "b")[0]["result"]
    fixed = start_process("control", *bus_args[0], "--lockstep", "--config", cfg, "--case", "5", "--fault-reset",
                          "--run-dir", str(tmp_path / "c"))
    fixed.p.wait(timeout=1200)
    res_c = load_run(tmp_path / "c")[0]
    rig.stop()
    assert res_c["complete"], res_c["result"]
    assert any(e["kind"] == "fault_reset" for e in res_c["events"])


@pytest.mark.vcan
def test_heartbeat_loss_stops_the_run(start_process, bus_args, tmp_path):
    cfg = lab(tmp_path, LAB_TEXT.replace("heartbeat_timeout_ms = 250.0", "heartbeat_timeout_ms = 400.0"))
    ctl, rig = run_pair(start_process, bus_args, tmp_path, "hb", config=cfg,
                        rig_extra=("--inject-fault-at", "0.2", "--inject-fault", "heartbeat"))
    res, data = load_run(tmp_path / "hb")
    assert not res["complete"] and "CiA 402 drive node 1: heartbeat lost" in res["result"], res["result"]
    assert data["time"][-1] > 0.2
    check_recording_complete(tmp_path / "hb", res, data)


def test_rated_current_mismatch_is_refused_at_start_up_naming_the_field(start_process, bus_args, tmp_path):
    cfg = lab(tmp_path, SLOW_OK.replace("rated_current = 30.0", "rated_current = 20.0"))
    ctl, rig = run_pair(start_process, bus_args, tmp_path, "rc", config=cfg, timeout=120)
    assert ctl.p.returncode == 2, ctl.output
    res = load_run(tmp_path / "rc")[0]
    assert "device.cia402.rated_current = 20.0 A, but the drive's motor rated current (0x6075) is 30000 mA" in res["result"]
    assert res["cycles"] == 0


def test_realtime_case5_through_cia402_and_dbc(start_process, bus_args, tmp_path):
    cfg = lab(tmp_path, extra=TOLERANT)

    def once(tag):
        ctl, rig = run_pair(start_process, bus_args, tmp_path, tag, config=cfg, lockstep=False)
        return (ctl, rig, *load_run(tmp_path / tag))

    # a stop other than a starved sensor (an implausible sample, a drive fault) fails the test
    _, (ctl, rig, res, data) = clean_realtime_run(once)
    assert res["complete"], res["result"]
    off = run_offline(load_config(cfg), 5).metrics
    m = res["metrics"]
    # 8 mm: on a host that misses 4 % of 1 ms wake-ups, runs with wake-up p99 5.7-8 ms overshot
    # 3.4-6.4 mm more than offline; at p99 0.5-1.5 ms, within 0.45 mm (protocol v1: within 0.5 mm
    # either way). Not the drive applying a target at the next SYNC: offline, one or two periods of
    # dead time add 0.3-0.7 mm (docs/performance.md). The tolerance fails a broken loop, not the host.
    wake = res["timing"]["wake_jitter_us"]
    seen = (f"overshoot {m['max_overshoot'] * 1e3:.2f} mm (offline {off.max_overshoot * 1e3:.2f}), worst stall "
            f"{wake['max'] / 1e3:.1f} ms, wake-up p99 {wake['p99']:.0f} us, held cycles {res['held_cycles']}")
    print(f"FIGURE lab realtime case 5: {seen}")
    assert abs(m["max_overshoot"] - off.max_overshoot) < 0.008, seen
    assert abs(m["steady_state_error"] - off.steady_state_error) < 0.002, seen
    # the arrival sway follows the host on the sticking rail (test_control.py SWAY_TOLERANCE_DEG)
    assert abs(m["sway_peak_to_peak"] - off.sway_peak_to_peak) < SWAY_TOLERANCE_DEG, seen
    lat = res["timing"]["latency_us"]
    # measured where the TPDO answering a cycle's SYNC came before the next SYNC: most cycles on a
    # quiet host (89.7 % seen in CI), far fewer on one that keeps the loop behind its clock, which
    # then sends SYNCs back to back (here 15-30 % of cycles without a new sample, each held); a
    # broken latency path measures none
    assert lat["measured"] > 0.2 * res["cycles"], (lat, seen)
    print(f"FIGURE lab realtime case 5: sway p-p {m['sway_peak_to_peak']:.4f} deg, chattering "
          f"{m['current_total_variation']:.0f} A/s, SYNC->TPDO latency median {lat['median']} us")


def test_lockstep_protocol_v1_sampled_on_sync_is_the_offline_run_bit_for_bit(start_process, bus_args, tmp_path):
    cfg = write(tmp_path, "v1sync.toml", "[device.sync]\nenabled = true\n")
    ctl, rig = run_pair(start_process, bus_args, tmp_path, "v1s", config=cfg)
    res, data = load_run(tmp_path / "v1s")
    assert ctl.p.returncode == 0 and res["complete"], ctl.output
    off = run_offline(load_config(cfg), 5)
    for col, v in off.data.items():
        assert np.array_equal(data[col], v), col
    s = rig.summary()
    assert s["sync"] and s["syncs"] >= res["cycles"] and s["plant_steps"] == res["cycles"]


def test_kill_9_of_the_controller_mid_run_removes_torque_through_the_drives_consumer_heartbeat(
        start_process, bus_args, tmp_path):
    """The emulated drive has no watchdog of its own (virtual_rig/cia402_node.py): only the consumer
    heartbeat the controller configured (0x1016) can take it off when the controller dies."""
    cfg = lab(tmp_path, extra=TOLERANT)
    c = load_config(cfg).device.cia402
    rig = start_process("rig", *bus_args[0], "--config", cfg)
    ctl = start_process("control", *bus_args[0], "--config", cfg, "--case", "5", "--run-dir", str(tmp_path / "k"))
    ctl.wait_line(lambda s: s.startswith("progress t=") and float(s.split("=")[1].split()[0]) >= 2.0, 120)
    import os
    import signal
    import time
    t_kill = time.monotonic()                          # CLOCK_MONOTONIC: the same clock in every process
    os.kill(ctl.p.pid, signal.SIGKILL)
    ctl.p.wait(timeout=10)
    time.sleep(1.0)
    rig.stop()
    s = rig.summary()
    node = s["devices"]["Cia402Node"]
    period = c.master_heartbeat_ms / 1000
    assert node["consumer_heartbeat_timeouts"] == 1 and node["abort_connection_reactions"] == 1
    assert node["last_emcy"] == "0x8130"                                     # heartbeat error
    assert node["cia402_state"] in ("switch on disabled", "quick stop active")
    assert s["state_at_exit"] != "ENABLED" and s["final_state"] != "ENABLED"
    gap = node["t_consumer_timeout"] - node["t_master_heartbeat"]
    after_kill = node["t_consumer_timeout"] - t_kill
    print(f"FIGURE kill -9: torque removed {after_kill * 1e3:.1f} ms after the kill, {gap * 1e3:.1f} ms after the "
          f"last heartbeat (consumer time {c.consumer_heartbeat_ms} ms, heartbeat period {c.master_heartbeat_ms} ms)")
    assert c.consumer_heartbeat_ms / 1000 <= gap < c.consumer_heartbeat_ms / 1000 + 0.05
    assert after_kill < 2 * period + 0.1                                     # two periods, with a loaded host's margin
