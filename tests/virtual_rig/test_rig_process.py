"""`hil rig` as a real subprocess on a real bus; the test plays the controller."""
import time
from pathlib import Path

import can
import pytest

from drivers.protocol_v1.codec import DriveFlags, EncoderStatus
from tests.helpers import ENABLE, RawLink, lockstep_exchange, wait_for


NO_RT = Path(__file__).with_name("no_realtime.toml")


def start_rig(start_process, bus_args, *extra):
    # Under emulation (vcan0 inside the VM) a SCHED_FIFO rig that cannot keep up never sleeps and
    # starves the test process on its vCPU: real-time rigs there run at normal priority.
    emulated = bus_args[0][1] == "socketcan" and "--lockstep" not in extra
    return start_process("rig", *bus_args[0], *extra, *(("--config", str(NO_RT)) if emulated else ()))


def emulated_bus(bus_args) -> bool:
    return bus_args[0][1] == "socketcan"          # SocketCAN runs only in the emulating VM here


def first_contact(link, timeout=60.0):
    """Wait for the rig's first frames, then send one disabled DRIVE_CMD as a controller does: the
    drive enables only on an edge (a disabled command, then ENABLE)."""
    assert wait_for(lambda: link.encoder.last is not None and link.psd.last is not None, timeout, link), \
        "the rig never sent ENCODER and PSD_ANGLE"
    link.command(0.0, 0, 0)


def lockstep_run(start_process, bus_args, test_bus, steps=300, current=10.0):
    rig = start_rig(start_process, bus_args, "--lockstep", "--scenario", "nominal")
    link = RawLink(test_bus)
    first_contact(link)
    lockstep_exchange(link, 0.0, ENABLE, 0)           # enables; the plant steps only while enabled before and after
    trace = []
    for k in range(steps):
        f = lockstep_exchange(link, current if k < steps // 2 else -current, ENABLE, k)
        trace.append((f.position_counts, link.psd.last.sway_angle, f.status))
    rig.stop()
    return trace, rig


def test_lockstep_moves_trolley_and_pendulum_and_is_repeatable(start_process, bus_args, test_bus):
    a, rig = lockstep_run(start_process, bus_args, test_bus)
    summary = rig.summary()
    assert summary["plant_steps"] == 300 and summary["frames_rejected"]["bad_crc"] == 0
    counts = [c for c, _, _ in a]
    sway = [s for _, s, _ in a]
    assert counts[149] - counts[0] > 1000            # positive current moved the trolley forward
    assert min(sway) < -1e-3                          # and the load swung back (eq. 2)
    assert all(st & EncoderStatus.DRIVE_ENABLED for *_, st in a)
    b, _ = lockstep_run(start_process, bus_args, test_bus)
    assert a == b                                      # bit-for-bit across two runs


@pytest.mark.vcan
def test_watchdog_trips_and_latches_until_fault_reset(start_process, bus_args, test_bus):
    # Under emulation (the VM lane) this test's own 1 kHz sender is too slow for a 20 ms watchdog.
    wd = 0.200 if bus_args[0][1] == "socketcan" else 0.020
    rig = start_rig(start_process, bus_args, "--watchdog-ms", str(wd * 1000))
    link = RawLink(test_bus)
    first_contact(link)
    # keep it enabled for a while at 1 kHz-ish, then go silent. Under emulation the VM can hold this
    # process or the rig longer than the watchdog while we send (a trip in the VM lane of 2026-12-22,
    # host quiet): that trip is the host's, so the phase is redone after a fault reset, at most 3
    # times, and says so; not enabled for any other reason fails at once.
    k = 0
    for attempt in range(3):
        t_end = time.monotonic() + 0.5
        while time.monotonic() < t_end:
            link.command(0.5, ENABLE, k)
            k += 1
            link.poll(time.monotonic(), timeout=0.001)
        if link.enabled:
            break
        st = link.encoder.last.status if link.encoder.last else None
        assert emulated_bus(bus_args) and st is not None and st & EncoderStatus.WATCHDOG_TRIPPED, (attempt, st)
        print(f"attempt {attempt}: the watchdog tripped while we sent at 1 kHz (the VM held one of us up): again")
        link.command(0.0, int(DriveFlags.FAULT_RESET), k)
        assert wait_for(lambda: not link.fault, 5.0, link)
        link.command(0.0, 0, k + 1)
        k += 2
    assert link.enabled
    t_last = time.monotonic()
    assert wait_for(lambda: link.fault, 5.0, link, step=0.0005)
    tripped_seen = link.encoder.t_last
    assert link.encoder.last.status & EncoderStatus.WATCHDOG_TRIPPED
    # the ENCODER frame that first shows the fault came within watchdog + 5 ms (+ one frame period),
    # generous for bus latency; under emulation (the VM lane at load 4 measured 241 ms for a 200 ms
    # watchdog) the bound only shows that it trips at all, and not far too late
    slack = 0.3 if bus_args[0][1] == "socketcan" else 0.010
    assert tripped_seen - t_last < wd + 0.005 + 0.002 + slack
    # enabling again without FAULT_RESET does nothing
    for j in range(20):
        link.command(0.5, ENABLE, k + j)
        link.poll(time.monotonic(), timeout=0.002)
    assert link.fault and not link.enabled
    link.command(0.0, int(DriveFlags.FAULT_RESET), k + 30)
    assert wait_for(lambda: not link.fault, 2.0, link)
    link.command(0.0, 0, k + 31)
    rig.stop()
    assert rig.p.returncode == 0


@pytest.mark.vcan
def test_quick_stop_disables_at_once(start_process, bus_args, test_bus):
    rig = start_rig(start_process, bus_args, "--lockstep")
    link = RawLink(test_bus)
    first_contact(link)
    for k in range(50):
        f = lockstep_exchange(link, 5.0, ENABLE, k)
    assert f.status & EncoderStatus.DRIVE_ENABLED
    f = lockstep_exchange(link, 5.0, ENABLE | DriveFlags.QUICK_STOP, 50)
    assert not f.status & EncoderStatus.DRIVE_ENABLED
    f = lockstep_exchange(link, 5.0, ENABLE | DriveFlags.QUICK_STOP, 51)   # held: stays disabled
    assert not f.status & EncoderStatus.DRIVE_ENABLED
    rig.stop()


@pytest.mark.vcan
def test_junk_flood_does_not_stop_the_rig_serving_a_valid_controller(start_process, bus_args, test_bus):
    import random
    rig = start_rig(start_process, bus_args, "--lockstep")
    link = RawLink(test_bus)
    first_contact(link)
    rnd = random.Random(5)
    junk = 0
    for k in range(200):
        for _ in range(10):       # ~10 junk frames per valid command, random ids and payloads
            cid = rnd.choice([0x110, 0x120, rnd.randrange(0x800)])
            data = bytes(rnd.randrange(256) for _ in range(rnd.randrange(9)))
            try:
                test_bus.send(can.Message(arbitration_id=cid, data=data, is_extended_id=False))
                junk += 1
            except can.CanError:
                pass
        lockstep_exchange(link, 1.0, ENABLE, k)
    rig.stop()
    s = rig.summary()
    assert s["plant_steps"] == 199                  # every command but the enabling one steps
    assert sum(s["frames_rejected"].values()) > 100     # the junk on our ids was seen and rejected
    assert s["final_state"] in ("DISABLED", "ENABLED")


def test_realtime_encoder_rate_within_one_percent(start_process, bus_args, test_bus):
    rig = start_rig(start_process, bus_args, "--duration", "10")
    rig.p.wait(timeout=60)
    rig.stop()
    s = rig.summary()
    assert s["encoder_rate_hz"] == pytest.approx(1000.0, rel=0.01)


def test_realtime_rig_stays_at_rest_until_the_first_enable(start_process, bus_args, test_bus):
    """The paper scenario's drag torque starts 1 s after ENABLE; before any ENABLE nothing moves."""
    rig = start_rig(start_process, bus_args)
    link = RawLink(test_bus)
    first_contact(link)
    first = link.encoder.last.position_counts
    wait_for(lambda: False, 2.0, link)                # 2 s of frames, past the disturbance's start
    assert link.encoder.frames > 100 and link.encoder.last.position_counts == first
    assert abs(link.psd.last.sway_angle) < 1e-6
    rig.stop()


def _vm_kb(pid: int) -> dict[str, int]:
    out = {}
    for line in open(f"/proc/{pid}/status"):
        if line.startswith(("VmRSS:", "VmLck:")):
            k, v = line.split(":")
            out[k] = int(v.split()[0])
    return out


def test_rig_memory_stays_flat_over_a_long_lockstep_run(start_process, bus_args, test_bus):
    """60 000 plant steps (a minute of rig time) as fast as the bus allows: the rig's memory after
    10 000 steps and after 60 000 is the same within 1 MB (its per-step cost list once grew by
    ~36 bytes a step, 1.8 MB over this run)."""
    rig = start_rig(start_process, bus_args, "--lockstep", "--scenario", "nominal", "--no-telemetry")
    link = RawLink(test_bus)
    first_contact(link)
    marks = {}
    for k in range(60_001):
        lockstep_exchange(link, 0.5 if (k // 2000) % 2 == 0 else -0.5, ENABLE, k)
        if k in (10_000, 60_000):
            marks[k] = _vm_kb(rig.p.pid)
    rig.stop()
    assert rig.summary()["plant_steps"] == 60_000     # every command but the enabling one steps
    grow = marks[60_000]["VmRSS"] - marks[10_000]["VmRSS"]
    print(f"FIGURE rig memory: {marks}")
    assert grow < 1024, marks
    assert marks[60_000].get("VmLck", 0) - marks[10_000].get("VmLck", 0) < 1024, marks


def test_a_backlog_of_syncs_does_not_silence_a_camera_on_its_own_clock(start_process, bus_args, test_bus, tmp_path):
    """A real camera's clock and a real drive's heartbeat do not wait for a busy node's receive
    queue: the rig under a SYNC flood (more than it can answer) keeps the camera near its rate."""
    from tests.hil.process.test_lab_rig import LAB_TEXT
    cfg = tmp_path / "lab.toml"
    cfg.write_text(LAB_TEXT)
    rig = start_process("rig", *bus_args[0], "--config", str(cfg), "--no-telemetry")
    cam = 0x2A5
    end = time.monotonic() + 60
    while (m := test_bus.recv(0.1)) is None or m.arbitration_id != cam:
        assert time.monotonic() < end, "the camera never sent"
    sync = can.Message(arbitration_id=0x080, data=b"", is_extended_id=False)
    seen, t0 = 0, time.monotonic()
    while time.monotonic() - t0 < 3.0:
        for _ in range(50):
            try:
                test_bus.send(sync)
            except can.CanError:
                pass
        while (m := test_bus.recv(0.0)) is not None:
            seen += m.arbitration_id == cam and time.monotonic() - t0 > 1.0
    rig.stop()
    s = rig.summary()
    assert s["syncs"] > 5000, s                     # the flood came in
    # 2 s at 1 kHz on its own clock; a rig draining its queue before its timers sent a few per second
    assert seen > 0.3 * 2000, (seen, s)


def test_a_recording_replayed_onto_a_fresh_rig_ten_times_is_taken_whole_each_time(start_process, tmp_path):
    """python-can's own can.player replays the controller's half of a recording onto a rig started
    for it, on crane_local (issue 20.5: one such replay once reached nothing, 0 frames accepted)."""
    import json
    import os
    import subprocess
    import sys
    from drivers.localbus import bus_root
    from drivers.protocol_v1.codec import Codec
    codec = Codec()
    path = tmp_path / "sent.log"
    log = can.Logger(str(path))
    for k in range(400):                          # a controller's lockstep commands, 1 ms apart
        cid, data = codec.encode_drive_cmd(0.0, 0, k)
        log.on_message_received(can.Message(timestamp=1_700_000_000.0 + k * 1e-3, arbitration_id=cid, data=data,
                                            is_extended_id=False, is_rx=False))
    log.stop()
    for i in range(10):
        ch = f"replay{os.getpid()}x{i}"
        rig = start_process("rig", "--lockstep", "-i", "crane_local", "-c", ch, "--no-telemetry")
        folder = Path(bus_root()) / ch
        end = time.monotonic() + 60
        while time.monotonic() < end and not (folder.is_dir() and any(folder.glob("*.sock"))):
            time.sleep(0.05)                      # the rig is on the bus: replay onto it
        played = subprocess.run([sys.executable, "-m", "can.player", "-i", "crane_local", "-c", ch, str(path)],
                                capture_output=True, text=True, timeout=120)
        assert played.returncode == 0, played.stderr
        time.sleep(0.3)
        rig.stop()
        s = rig.summary()
        assert s["frames_accepted"] == 400 and not any(s["frames_rejected"].values()), (i, json.dumps(s)[:400])
