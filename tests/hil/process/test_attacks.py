"""Hostile input and faults end to end: `hil control` against `hil rig` on a real bus, with the test
as the attacker. Each test states the attack and checks what the rig did and what was recorded."""
import json
import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time

import can
import numpy as np
import pytest

from drivers.bus import open_bus
from drivers.protocol_v1.codec import Codec, DriveFlags, EncoderStatus
from hil.offline.report import read_csv
from tests.conftest import progress_time
from tests.hil.process.test_control import (PROTO, RIG_WATCHDOG, TOLERANT, check_recording_complete, disable_commands_at_end,
                                    load_run, run_pair, write)

ENABLE = int(DriveFlags.ENABLE)


class Spoofer(threading.Thread):
    """Answers each of the controller's ENABLE DRIVE_CMDs at once with its own ENABLE at 30 A that
    takes the *next* counter, so the controller's next frame arrives with a counter already used."""

    def __init__(self, bus_cfg):
        super().__init__(daemon=True)
        self.bus = open_bus(bus_cfg)
        self.codec = Codec(PROTO)
        self.sent: list[float] = []
        self.encoder: list[tuple[float, bool]] = []     # (time, DRIVE_ENABLED) of every ENCODER frame seen
        self.done = threading.Event()
        self.armed = threading.Event()                  # attacks only once set
        self.drive_cmds_seen = 0

    def run(self):
        try:
            while not self.done.is_set():
                msg = self.bus.recv(0.05)
                if msg is not None and msg.arbitration_id == PROTO.encoder_id:
                    self.encoder.append((msg.timestamp, bool(msg.data[4] & EncoderStatus.DRIVE_ENABLED)))
                if msg is None or msg.arbitration_id != PROTO.drive_cmd_id:
                    continue
                self.drive_cmds_seen += 1
                if not self.armed.is_set():
                    continue
                if msg.data[2] != ENABLE or (self.sent and msg.timestamp < self.sent[-1]):
                    continue
                self.codec._tx[PROTO.drive_cmd_id] = (msg.data[6] + 1) & 0xFF
                cid, data = self.codec.encode_drive_cmd(30.0, ENABLE, 0)
                self.sent.append(time.time())
                self.bus.send(can.Message(arbitration_id=cid, data=data, is_extended_id=False))
        finally:
            self.bus.shutdown()


def test_a_spoofer_taking_the_next_counter_cannot_lock_out_the_stop(start_process, bus_args, tmp_path):
    """Attack: a node takes the next rolling counter (issue 9.3). Expected: the controller sees a
    second sender and stops, its QUICK_STOP is honoured whatever its counter, the rig latches
    COUNTER_CONFLICT, and the drive is off within a few ms of the first spoofed frame."""
    cfg = write(tmp_path, "rt.toml", TOLERANT)
    spoofer = Spoofer(bus_args[1])          # on the bus first, listening; it attacks from t = 1 s
    spoofer.start()
    rig = start_process("rig", *bus_args[0], "--config", cfg, *RIG_WATCHDOG)
    ctl = start_process("control", *bus_args[0], "--case", "5", "--run-dir", str(tmp_path / "s"), "--config", cfg)
    ctl.wait_line(lambda s: (progress_time(s) or 0) >= 1.0, timeout=60)
    spoofer.armed.set()
    ctl.p.wait(timeout=60)
    time.sleep(0.3)
    spoofer.done.set()
    spoofer.join(10)
    ctl.stop()
    rig.stop()
    assert ctl.p.returncode == 3, f"spoofer saw {spoofer.drive_cmds_seen} DRIVE_CMDs, sent {len(spoofer.sent)}\n" + ctl.output
    res, data = load_run(tmp_path / "s")
    assert ("second sender on DRIVE_CMD" in res["result"] or "COUNTER_CONFLICT" in res["result"]
            or "out of sequence" in res["result"]), res["result"]
    assert spoofer.sent, "the spoofer never sent"
    frames = check_recording_complete(tmp_path / "s", res, data)
    disable_commands_at_end(frames)
    s = rig.summary()
    # Either the rig saw the conflict (FAULT, latched), or the controller's stop came first and the
    # spoofer's frame then arrived stale: never left enabled.
    assert (s["state_at_exit"], s["fault_code"]) in (("FAULT", "COUNTER_CONFLICT"), ("DISABLED", "NONE")), s
    # how long the spoofer had the drive, from the rig's ENCODER frames as a bus node sees them (the
    # issue measured the drive still at 30 A 22 ms after the controller's disable)
    t0 = spoofer.sent[0]
    after = [(t, on) for t, on in spoofer.encoder if t > t0]
    first_off = next(t for t, on in after if not on)
    print(f"FIGURE spoofer: drive off {1e3 * (first_off - t0):.1f} ms after the first spoofed frame; "
          f"rig {s['state_at_exit']}/{s['fault_code']}; controller: {res['result']}")
    assert first_off - t0 < 0.050, first_off - t0
    assert not any(on for t, on in after if t > first_off)   # and it stayed off


def test_junk_datagrams_and_unpackable_frames_crash_neither_process(start_process, udp_bus_args, tmp_path):
    """Attack: `sendto(b"junk")` and a datagram python-can cannot unpack (an 11-bit frame with id
    0x900) on udp_multicast, in both processes' sockets, during a run (issue 9.2). Expected: both
    count them and go on; the run completes and its folder is whole."""
    from can.interfaces.udp_multicast.utils import pack_message
    cfg = write(tmp_path, "short.toml", "[trajectory]\nduration = 12.0\n")
    port = int(udp_bus_args[0][-1].split("=")[1])
    rig = start_process("rig", *udp_bus_args[0], "--lockstep", "--config", cfg)
    ctl = start_process("control", *udp_bus_args[0], "--lockstep", "--config", cfg, "--case", "5",
                        "--run-dir", str(tmp_path / "j"))
    # the attack starts once the loop runs: on a loaded host the controller can take seconds to
    # import and bring up, and junk sent before it joins the group reaches only the rig
    ctl.wait_line(lambda s: progress_time(s) is not None, timeout=60)
    bad = can.Message(arbitration_id=0x123, data=b"\x01", is_extended_id=False)
    raw = pack_message(bad).replace(b"\xcd\x01\x23", b"\xcd\x09\x00")   # msgpack uint16 0x123 -> 0x900
    assert raw != pack_message(bad)
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, 0)
    sent = 0
    while ctl.p.poll() is None and sent < 300:
        s.sendto(b"junk", ("239.74.163.2", port))
        s.sendto(raw, ("239.74.163.2", port))
        sent += 2
        time.sleep(0.005)
    ctl.p.wait(timeout=120)
    ctl.stop()
    rig.stop()
    assert ctl.p.returncode == 0, ctl.output
    res, data = load_run(tmp_path / "j")
    assert res["complete"] and res["recv_errors"] > 0 and "CanOperationError" in res["last_recv_error"]
    check_recording_complete(tmp_path / "j", res, data)
    assert rig.summary()["recv_errors"] > 0
    print(f"FIGURE junk: {sent} datagrams sent; recv errors controller {res['recv_errors']}, "
          f"rig {rig.summary()['recv_errors']}; run {res['result']}, {res['cycles']} cycles")
    # on udp_multicast every DRIVE_CMD comes back to its sender: logged once all the same
    frames = list(can.LogReader(str(tmp_path / "j" / "bus.log")))
    cmds = [m for m in frames if m.arbitration_id == PROTO.drive_cmd_id]
    assert all(not m.is_rx for m in cmds)
    assert len(cmds) == res["cycles"] + 4           # + the first disabled command, the enable, QUICK_STOP, disable
    ts = [m.timestamp for m in frames]
    assert all(b >= a for a, b in zip(ts, ts[1:]))   # monotonic: can.player replays it in order


def test_fault_reset_recovers_a_latched_fault_in_real_time(start_process, bus_args, tmp_path):
    """A FAULT latched by one run is cleared by `hil control --fault-reset` in the next (issue 9.7),
    and refused without it."""
    cfg = write(tmp_path, "rt.toml", TOLERANT + "[trajectory]\nduration = 6.0\n")
    # early, so the trolley has hardly moved when the next run starts from where it stopped
    rig = start_process("rig", *bus_args[0], "--config", cfg, *RIG_WATCHDOG, "--inject-fault-at", "0.1")
    runs = {}
    for tag, extra in (("first", ()), ("no-reset", ()), ("reset", ("--fault-reset",))):
        ctl = start_process("control", *bus_args[0], "--case", "5", "--run-dir", str(tmp_path / tag),
                            "--config", cfg, "--no-telemetry", *extra)
        ctl.p.wait(timeout=120)
        ctl.stop()
        runs[tag] = (ctl.p.returncode, json.loads((tmp_path / tag / "result.json").read_text()))
    rig.stop()
    assert runs["first"][0] == 3 and "FAULT (INJECTED)" in runs["first"][1]["result"]
    assert runs["no-reset"][0] == 3 and "--fault-reset" in runs["no-reset"][1]["result"]
    # the rig injects its fault once (0.5 s after its first ENABLE), so after the reset the run completes
    assert runs["reset"][0] == 0, runs["reset"][1]["result"]
    assert any(e["kind"] == "fault_reset" for e in runs["reset"][1]["events"])


def test_kill_9_keeps_the_csv_rows_up_to_the_last_quarter_second(start_process, bus_args, tmp_path):
    cfg = write(tmp_path, "rt.toml", TOLERANT)
    rig = start_process("rig", *bus_args[0], "--config", cfg, *RIG_WATCHDOG)
    ctl = start_process("control", *bus_args[0], "--case", "5", "--run-dir", str(tmp_path / "k"), "--config", cfg)
    line = ctl.wait_line(lambda s: (progress_time(s) or 0) >= 2.0, timeout=60)
    ctl.p.kill()
    ctl.p.wait(timeout=30)
    time.sleep(1.0)                   # longer than the rig's 300 ms watchdog
    rig.stop()
    data = read_csv(tmp_path / "k" / "timeseries.csv")
    t_seen = progress_time(line)
    assert len(data["time"]) > 0 and data["time"][-1] >= t_seen - 0.5
    assert np.all(np.diff(data["time"]) > 0) and not np.isnan(data["current_cmd"]).any()
    # the rig's watchdog stopped the drive nobody commanded any more
    assert rig.summary()["fault_code"] == "WATCHDOG"


def test_run_dir_is_never_overwritten_without_force(start_process, host_bus_args, tmp_path):
    bus_args = host_bus_args            # refused before any bus is opened
    d = tmp_path / "taken"
    d.mkdir()
    (d / "result.json").write_text("{}")
    ctl = start_process("control", *bus_args[0], "--case", "5", "--run-dir", str(d), "--no-telemetry")
    ctl.p.wait(timeout=60)
    ctl.stop()
    assert ctl.p.returncode == 2 and "--force" in ctl.output
    assert (d / "result.json").read_text() == "{}"


def small_tmpfs(path, size: str):
    """A tmpfs of `size` mounted at `path` (the caller unmounts it); skips where it cannot be mounted."""
    if os.getuid() != 0:
        pytest.skip("needs root to mount a small tmpfs")
    path.mkdir()
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(path)], capture_output=True)
    if r.returncode:
        pytest.skip(f"cannot mount a tmpfs here: {r.stderr.decode().strip()}")
    return path


def test_disk_full_is_refused_before_the_drive_is_touched(start_process, host_bus_args, tmp_path):
    """A run folder on a 1 MB filesystem (the recording needs ~18 MB): error before any ENABLE."""
    bus_args = host_bus_args
    small = small_tmpfs(tmp_path / "small", "1m")
    try:
        ctl = start_process("control", *bus_args[0], "--case", "5", "--run-dir", str(small / "r"), "--no-telemetry")
        ctl.p.wait(timeout=60)
        ctl.stop()
        assert ctl.p.returncode == 2 and "MB free" in ctl.output, ctl.output
    finally:
        subprocess.run(["umount", str(small)], capture_output=True)


def test_disk_full_mid_run_stops_safely_and_keeps_readable_files_and_the_result(start_process, host_bus_args, tmp_path):
    """The disk fills while the run goes (issue 18.5; it used to exit 1 with no result.json and half a
    CSV row): a safe stop naming the disk, result.json written in the room kept for it, every CSV
    row and bus.log line whole, the drive disabled."""
    bus_args = host_bus_args
    disk = small_tmpfs(tmp_path / "disk", "40m")
    try:
        rig = start_process("rig", *bus_args[0], "--lockstep", "--no-telemetry")
        ctl = start_process("control", *bus_args[0], "--lockstep", "--case", "5", "--run-dir", str(disk / "r"),
                            "--no-telemetry")
        ctl.wait_line(lambda s: s.startswith("progress t="), timeout=120)
        with open(disk / "filler", "wb") as f:              # fill the disk to the last block
            try:
                while True:
                    f.write(bytes(1 << 16))
                    f.flush()
            except OSError:
                pass
        ctl.p.wait(timeout=300)
        ctl.stop()
        rig.stop()
        run = disk / "r"
        res = json.loads((run / "result.json").read_text())
        assert ctl.p.returncode == 3 and not res["complete"], ctl.output
        assert "recording failed" in res["result"] and "No space left on device" in res["result"], res["result"]
        assert rig.summary()["state_at_exit"] != "ENABLED"
        header, *rows = (run / "timeseries.csv").read_text().split("\n")
        assert rows[-1] == "" and all(len(r.split(",")) == len(header.split(",")) for r in rows[:-1])
        t = [float(r.split(",")[0]) for r in rows[:-1]]
        assert t and np.allclose(np.diff(t), 1e-3)                 # whole rows, one per cycle, up to the failure
        log = (run / "bus.log").read_text()
        assert log.endswith("\n") and all(re.fullmatch(r"\(\d+\.\d+\) \S+ [0-9A-F]+#[0-9A-F]* [RT]", x)
                                          for x in log.splitlines())
        assert not (run / "result.json.reserve").exists()
    finally:
        subprocess.run(["umount", "-l", str(disk)], capture_output=True)


def test_bus_log_replays_into_a_rig_without_one_stale_counter(start_process, bus_args, tmp_path):
    """bus.log holds each DRIVE_CMD once, in order: replayed with can.player into a fresh rig, every
    DRIVE_CMD is accepted (the issue saw 15 001 stale-counter rejections)."""
    cfg = write(tmp_path, "short.toml", "[trajectory]\nduration = 6.0\n")
    ctl, rig = run_pair(start_process, bus_args, tmp_path, "rec", config=cfg)
    assert ctl.p.returncode == 0, ctl.output
    log = tmp_path / "rec" / "bus.log"
    cmds = [m for m in can.LogReader(str(log)) if m.arbitration_id == PROTO.drive_cmd_id]
    n_cmds, last_counter = len(cmds), cmds[-1].data[6]
    rig2 = start_process("rig", *bus_args[0], "--lockstep", "--config", cfg, "--no-telemetry")
    rig2.wait_line(lambda s: s.startswith("rig: "), 60)
    latest = {}                              # the rig's last ENCODER frame, read all along (never a full queue)
    done = threading.Event()

    def follow():
        watch = open_bus(bus_args[1])
        while not done.is_set():
            m = watch.recv(0.1)
            if m is not None and m.arbitration_id == PROTO.encoder_id:
                latest["echo"], latest["enabled"] = m.data[5], bool(m.data[4] & EncoderStatus.DRIVE_ENABLED)
        watch.shutdown()

    follower = threading.Thread(target=follow, daemon=True)
    follower.start()
    time.sleep(0.5)
    subprocess.run([sys.executable, "-m", "can.player", *bus_args[0], str(log)], check=True, timeout=300,
                   capture_output=True)
    end = time.monotonic() + 60             # until the rig has answered the final disable (a loaded host lags)
    while time.monotonic() < end and not (latest.get("echo") == last_counter and latest.get("enabled") is False):
        time.sleep(0.05)
    done.set()
    follower.join(5)
    rig2.stop(signal.SIGTERM)
    s = rig2.summary()
    assert sum(s["frames_rejected"].values()) == 0 and s["frames_lost"] == 0, s
    assert s["frames_accepted"] == n_cmds and s["last_command_flags"] == 0, s


def test_bus_off_mid_run_stops_safely_with_the_recording_complete(start_process, bus_args, tmp_path):
    """A bus-off error frame (what a SocketCAN controller reports when it leaves the bus) arrives 1 s
    into a lockstep run: the controller stops, names it, disables, and every cycle is recorded."""
    node = open_bus(bus_args[1])                     # on the bus before the processes: they connect to it
    rig = start_process("rig", *bus_args[0], "--lockstep")
    ctl = start_process("control", *bus_args[0], "--lockstep", "--case", "5", "--run-dir", str(tmp_path / "r"))
    ctl.wait_line(lambda s: (progress_time(s) or 0) >= 1.0, timeout=300)
    node.send(can.Message(arbitration_id=0x040, data=bytes(8), is_error_frame=True, is_extended_id=False))
    ctl.p.wait(timeout=300)
    node.shutdown()
    ctl.p.wait(timeout=300)
    rig.stop()
    res, data = load_run(tmp_path / "r")
    assert not res["complete"] and res["result"].startswith("CAN bus-off"), res["result"]
    assert res["error_frames"] == 1 and res["bus_fault"].startswith("CAN bus-off")
    frames = check_recording_complete(tmp_path / "r", res, data)
    disable_commands_at_end(frames)
    assert data["time"][-1] >= 1.0
