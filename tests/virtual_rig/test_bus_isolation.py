"""Nothing off this host can command the rig on the default bus (docs/deployment.md, threat model).

A second network namespace joined to the test's by a veth pair stands in for a LAN host (link-local
addresses, both ends in private namespaces: nothing leaves the machine). It sends valid ENABLE
DRIVE_CMDs at 30 A, unicast to the test namespace's address and to the multicast group, on the
ports a rig would use. On python-can's udp_multicast (bound to 0.0.0.0) the rig acts on them: the
threat is real and this test can see it. On crane_local, the default, nothing arrives.
"""
import os
import shutil
import subprocess
import sys
import time

import pytest

from tests.virtual_rig.test_rig_process import NO_RT

ATTACK = r"""
import socket, sys, time
import can
from can.interfaces.udp_multicast.utils import pack_message
from drivers.protocol_v1.codec import Codec, DriveFlags
target, group, ports = sys.argv[1], sys.argv[2], [int(p) for p in sys.argv[3].split(",")]
codec = Codec()
s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
s.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, socket.inet_aton("169.254.77.2"))
s.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, 1)
for k in range(300):
    cid, data = codec.encode_drive_cmd(30.0, int(DriveFlags.ENABLE) if k else 0, k)   # an enable edge
    d = pack_message(can.Message(arbitration_id=cid, data=data, is_extended_id=False, timestamp=time.time()))
    for p in ports:
        s.sendto(d, (target, p))
        s.sendto(d, (group, p))
    time.sleep(0.002)
"""


def _ip(*args, ns_pid=None):
    pre = ["nsenter", "-t", str(ns_pid), "-n"] if ns_pid else []
    subprocess.run([*pre, "ip", *args], check=True, timeout=30)


@pytest.fixture
def lan_host():
    """pid of a process in a second network namespace, linked to ours: 169.254.77.1 here, .2 there."""
    if os.getuid() != 0 or not all(shutil.which(t) for t in ("ip", "unshare", "nsenter")):
        pytest.skip("needs root, ip, unshare and nsenter to build a second network namespace")
    if os.environ.get("HIL_IN_PRIVATE_NETNS") != "1":
        pytest.skip("run inside a private network namespace (netns-run / .ci/run)")
    peer = subprocess.Popen(["unshare", "--net", "--", "sleep", "300"])
    try:
        time.sleep(0.2)
        _ip("link", "add", "hilatk0", "type", "veth", "peer", "name", "hilatk1", "netns", str(peer.pid))
        _ip("addr", "add", "169.254.77.1/30", "dev", "hilatk0")
        _ip("link", "set", "hilatk0", "up")
        _ip("addr", "add", "169.254.77.2/30", "dev", "hilatk1", ns_pid=peer.pid)
        _ip("link", "set", "hilatk1", "up", ns_pid=peer.pid)
        _ip("link", "set", "lo", "up", ns_pid=peer.pid)
        yield peer.pid
    finally:
        peer.kill()
        peer.wait()
        subprocess.run(["ip", "link", "del", "hilatk0"], capture_output=True, timeout=30)


@pytest.mark.parametrize("kind", ["udp_multicast", "crane_local"])
def test_a_lan_host_cannot_command_the_rig_on_the_default_bus(kind, lan_host, start_process, tmp_path, monkeypatch):
    monkeypatch.setenv("HIL_LOCALBUS_DIR", str(tmp_path / "bus"))
    port = 43113
    bus = (["-i", "udp_multicast", "-c", "239.74.163.2", "--bus-kwargs", f"port={port}"] if kind == "udp_multicast"
           else [])                                        # crane_local: the default with no vcan0
    if kind == "crane_local" and os.path.exists("/sys/class/net/vcan0"):
        bus = ["-i", "crane_local"]
    rig = start_process("rig", *bus, "--config", str(NO_RT), "--no-telemetry", "--duration", "6")
    rig.wait_line(lambda line: line.startswith("rig: "), 60)
    time.sleep(1.0)
    env = dict(os.environ, PYTHONPATH=os.getcwd())
    subprocess.run(["nsenter", "-t", str(lan_host), "-n", sys.executable, "-c", ATTACK,
                    "169.254.77.1", "239.74.163.2", f"{port},{port + 1}"], check=True, timeout=60, env=env)
    rig.p.wait(timeout=60)
    rig.stop()
    s = rig.summary()
    print(f"FIGURE isolation {kind}: accepted {s['frames_accepted']}, state at exit {s['state_at_exit']}/{s['fault_code']}")
    if kind == "udp_multicast":
        assert "0.0.0.0" in rig.output                     # the exposure warning was printed
        assert s["frames_accepted"] > 0 and s["last_command_flags"] == 1   # the threat is real:
        # enabled at 30 A: into the end stop (TRAVEL_END_STOP), or the watchdog after the last frame
        assert s["state_at_exit"] == "FAULT" and s["fault_code"] in ("TRAVEL_END_STOP", "WATCHDOG")
    else:
        assert "rig: real-time on crane_local:crane" in rig.output
        assert s["frames_accepted"] == 0 and s["last_command_flags"] is None
        assert sum(s["frames_rejected"].values()) == 0 and s["state_at_exit"] == "DISABLED"
