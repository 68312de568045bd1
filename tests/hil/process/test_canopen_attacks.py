"""Attacks on the CANopen path from another node on the bus (issue 18.1, 18.2): frames only the master
may send (NMT, SDO requests to its drive, SYNC, RPDO1) stop the run with the frame named, the drive ends
disabled, and the frame is in bus.log. Lockstep, so the same test runs in the VM lane too."""
import time

import can
import pytest

from drivers.bus import open_bus
from tests.conftest import progress_time
from tests.hil.process.test_control import check_recording_complete, load_run, short_if_emulated
from tests.hil.process.test_lab_rig import lab


@pytest.mark.parametrize("cid, data, words", [
    pytest.param(0x000, b"\x80\x01", "an NMT command from another node on the bus: 000#8001",   # node 1 to PRE-OP
                 marks=pytest.mark.vcan),      # (the detection does not depend on the bus: one attack in the VM lane)
    (0x000, b"\x02\x00", "an NMT command from another node on the bus: 000#0200"),        # every node to STOPPED
    (0x601, bytes.fromhex("2375600000e09304"), "an SDO request to CiA 402 drive node 1 from another node on the bus: "
                                               "601#2375600000E09304"),              # 0x6075 = 300 A
    (0x080, b"", "a second SYNC producer from another node on the bus: 080#"),
    # a second master's RPDO1 (operation enabled, +32767 per mille: nothing this controller sends)
    (0x201, bytes.fromhex("0f00ff7f"), "a second master on RPDO1 0x201"),
])
def test_a_frame_only_the_master_may_send_stops_the_run_and_is_recorded(start_process, bus_args, tmp_path, cid, data,
                                                                      words):
    cfg = lab(tmp_path, extra=short_if_emulated(bus_args))
    attacker = open_bus(bus_args[1])
    try:
        rig = start_process("rig", *bus_args[0], "--lockstep", "--config", cfg)
        ctl = start_process("control", *bus_args[0], "--lockstep", "--config", cfg, "--case", "5",
                            "--run-dir", str(tmp_path / "a"))
        ctl.wait_line(lambda s: (progress_time(s) or 0) >= 1.0, timeout=600)
        t_attack = time.time()                 # the wall clock bus.log's timestamps are on
        attacker.send(can.Message(arbitration_id=cid, data=data, is_extended_id=False))
        ctl.p.wait(timeout=600)
    finally:
        attacker.shutdown()
    rig.stop()
    res, rows = load_run(tmp_path / "a")
    assert ctl.p.returncode == 3 and not res["complete"], ctl.output
    assert words in res["result"], res["result"]
    s = rig.summary()
    assert s["state_at_exit"] != "ENABLED" and s["final_state"] != "ENABLED", s
    check_recording_complete(tmp_path / "a", res, rows)
    text = f"{cid:03X}#{data.hex().upper()}"
    logged = [line.split() for line in (tmp_path / "a" / "bus.log").read_text().splitlines()]
    # (on vcan every frame from this host is flagged T, so the direction cannot tell the attacker's copy)
    if cid == 0x080:                           # this controller sends SYNC too: every one the rig got is logged
        assert sum(x[2] == text for x in logged) == s["syncs"], "the spoofed SYNC is not in bus.log"
    else:                                      # nothing this controller sends after start-up
        assert any(x[2] == text and float(x[0].strip("()")) >= t_attack for x in logged), "not in bus.log"


# A node that joins crane_local as every node does (a listed socket) but connects to the rig only and
# drives it: on CAN the controller would hear its frames; on a point-to-point bus it must notice the node.
RIG_ONLY_NODE = """
import glob, os, socket, sys, time
folder, rig_pid, frame = sys.argv[1], int(sys.argv[2]), bytes.fromhex(sys.argv[3])
l = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
l.bind(os.path.join(folder, f"{os.getpid():010d}-0000.sock")); l.listen(4)
(target,) = glob.glob(os.path.join(folder, f"{rig_pid:010d}-*.sock"))
s = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
s.connect(target)
print("joined", flush=True)
for _ in range(int(sys.argv[4])):
    s.send(frame)
    time.sleep(0.001)
print("sent", flush=True)
time.sleep(120)
"""


def rig_only_node(bus_cfg, rig_pid: int, count: int):
    """The node above (a subprocess), sending `count` RPDO1 frames (operation enabled, +32767 per mille)."""
    import subprocess
    import sys

    from drivers.localbus import bus_root, pack
    frame = pack(can.Message(arbitration_id=0x201, data=bytes.fromhex("0f00ff7f"), is_extended_id=False)).hex()
    return subprocess.Popen([sys.executable, "-c", RIG_ONLY_NODE, f"{bus_root()}/{bus_cfg.channel}", str(rig_pid), frame,
                             str(count)], stdout=subprocess.PIPE, text=True)


def test_a_node_that_talks_only_to_the_rig_stops_the_run(start_process, host_bus_args, tmp_path):
    """crane_local is point-to-point: a node connected to the rig alone could drive it unheard. The
    controller names it (pid and command line) within UNSEEN_AFTER_S, stops, and the drive ends disabled."""
    from drivers.localbus import UNSEEN_AFTER_S
    cfg = lab(tmp_path)
    rig = start_process("rig", *host_bus_args[0], "--lockstep", "--config", cfg)
    ctl = start_process("control", *host_bus_args[0], "--lockstep", "--config", cfg, "--case", "5",
                        "--run-dir", str(tmp_path / "a"))
    ctl.wait_line(lambda s: (progress_time(s) or 0) >= 0.5, timeout=600)
    node = rig_only_node(host_bus_args[1], rig.p.pid, 0)      # joins and says nothing (yet)
    try:
        assert node.stdout.readline().strip() == "joined"
        t_join = time.monotonic()
        ctl.p.wait(timeout=120)
        took = time.monotonic() - t_join
    finally:
        node.kill()
        node.wait()
    rig.stop()
    res, rows = load_run(tmp_path / "a")
    assert ctl.p.returncode == 3 and not res["complete"], ctl.output
    assert f"a node on the bus is not connected to this controller: pid {node.pid} (" in res["result"], res["result"]
    assert UNSEEN_AFTER_S - 0.1 <= took < UNSEEN_AFTER_S + 3.0, took      # the alarm's grace, then ~16 Hz checks
    s = rig.summary()
    assert s["state_at_exit"] != "ENABLED" and s["final_state"] != "ENABLED", s
    check_recording_complete(tmp_path / "a", res, rows)


def test_a_controller_refuses_to_start_beside_a_node_that_talks_only_to_the_rig(start_process, host_bus_args, tmp_path):
    cfg = lab(tmp_path)
    rig = start_process("rig", *host_bus_args[0], "--lockstep", "--config", cfg)
    rig.wait_line(lambda s: s.startswith("rig: "), timeout=120)          # its bus is open
    node = rig_only_node(host_bus_args[1], rig.p.pid, 0)
    try:
        assert node.stdout.readline().strip() == "joined"
        ctl = start_process("control", *host_bus_args[0], "--lockstep", "--config", cfg, "--case", "5",
                            "--run-dir", str(tmp_path / "a"))
        ctl.p.wait(timeout=120)
    finally:
        node.kill()
        node.wait()
    rig.stop()
    assert ctl.p.returncode == 2, ctl.output                  # start-up refused: nothing enabled
    assert f"a node on the bus is not connected to this controller: pid {node.pid} (" in ctl.output, ctl.output
    s = rig.summary()
    assert s["frames_accepted"] == 0 and s["plant_steps"] == 0, s     # the controller sent the rig nothing
