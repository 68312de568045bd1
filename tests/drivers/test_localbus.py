"""The host-local default bus (drivers/localbus.py): delivery, isolation, junk, permissions."""
import os
import socket
import stat
import subprocess
import sys
import time

import can
import pytest

from drivers.localbus import LocalBus, bus_root, pack


@pytest.fixture
def root(tmp_path, monkeypatch):
    d = tmp_path / "bus"
    monkeypatch.setenv("HIL_LOCALBUS_DIR", str(d))
    return d


def msg(i: int, data: bytes = b"\x01\x02") -> can.Message:
    return can.Message(arbitration_id=i, data=data, is_extended_id=False)


def drain(bus, timeout=0.1):
    out = []
    while (m := bus.recv(timeout)) is not None:
        out.append(m)
    return out


def test_every_other_node_gets_each_frame_once_and_none_its_own(root):
    a, b = LocalBus("ch"), LocalBus("ch")
    other = LocalBus("elsewhere")
    try:
        for i in range(500):
            a.send(msg(0x100 + (i % 16), bytes([i & 0xFF] * 8)))
        got = drain(b)
        assert [m.arbitration_id for m in got] == [0x100 + (i % 16) for i in range(500)]
        assert [m.data[0] for m in got] == [i & 0xFF for i in range(500)]
        assert drain(a, 0.05) == [] and drain(other, 0.05) == []
        late = LocalBus("ch")                     # joins later: gets frames from then on, both ways
        try:
            b.send(msg(0x7FF))
            assert [m.arbitration_id for m in drain(a)] == [0x7FF]
            assert [m.arbitration_id for m in drain(late)] == [0x7FF]
            late.send(can.Message(arbitration_id=0x1ABCDEF0, data=b"ext", is_extended_id=True))
            (m,) = drain(a)
            assert m.is_extended_id and m.arbitration_id == 0x1ABCDEF0 and m.data == b"ext"
            assert len(drain(b)) == 1
        finally:
            late.shutdown()
        a.send(msg(1))                            # a peer that left is dropped, not an error
        assert len(drain(b)) == 1
    finally:
        for bus in (a, b, other):
            bus.shutdown()
    assert os.listdir(root / "ch") == []         # sockets removed on shutdown


def test_junk_is_counted_and_skipped_never_raised(root):
    a, b = LocalBus("ch"), LocalBus("ch")
    intruder = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
    try:
        intruder.connect(b.path)
        for junk in (b"junk", b"", b"CL\x01" + bytes(40), bytes(5000)):
            if junk:
                intruder.send(junk)
        bad_id = bytearray(pack(msg(5)))
        bad_id[5:9] = (0x900).to_bytes(4, "little")          # an 11-bit frame with id 0x900
        intruder.send(bytes(bad_id))
        a.send(msg(0x42))
        got = drain(b)
        assert [m.arbitration_id for m in got] == [0x42]
        assert b.rx_malformed == 4
    finally:
        intruder.close()
        a.shutdown()
        b.shutdown()


def test_a_folder_other_users_could_write_is_refused(root):
    os.makedirs(root, mode=0o700)
    os.chmod(root, 0o777)
    with pytest.raises(can.CanInitializationError, match="mode 0777"):
        LocalBus("ch")
    os.chmod(root, 0o700)
    if os.getuid() == 0:
        os.chown(root, 65534, 65534)
        with pytest.raises(can.CanInitializationError, match="belongs to uid 65534"):
            LocalBus("ch")


@pytest.mark.skipif(os.getuid() != 0, reason="needs root to act as another user")
def test_another_local_user_cannot_send(root):
    bus = LocalBus("ch")
    try:
        code = ("import os, socket, sys\n"
                "os.setgid(65534); os.setuid(65534)\n"
                "s = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)\n"
                "try:\n    s.connect(sys.argv[1])\nexcept PermissionError:\n    sys.exit(7)\n"
                "sys.exit(0)\n")
        r = subprocess.run([sys.executable, "-c", code, bus.path], timeout=30)
        assert r.returncode == 7
    finally:
        bus.shutdown()


def test_default_root_is_private_per_user(monkeypatch):
    monkeypatch.delenv("HIL_LOCALBUS_DIR", raising=False)
    monkeypatch.delenv("XDG_RUNTIME_DIR", raising=False)
    assert bus_root() == f"/tmp/crane-hil-bus-{os.getuid()}"
    bus = LocalBus("ch-default-test")
    try:
        st = os.stat(bus_root())
        assert stat.S_IMODE(st.st_mode) == 0o700 and st.st_uid == os.getuid()
    finally:
        bus.shutdown()


def test_no_network_socket_is_opened(root):
    """Nothing off this host can reach the bus: it holds no AF_INET/AF_INET6 socket at all."""
    def inet_inodes() -> set[str]:
        out = set()
        for f in ("tcp", "tcp6", "udp", "udp6", "raw", "raw6"):
            try:
                lines = open(f"/proc/net/{f}").read().splitlines()[1:]
            except OSError:
                continue
            out.update(line.split()[9] for line in lines)
        return out

    def my_socket_inodes() -> set[str]:
        out = set()
        for fd in os.listdir("/proc/self/fd"):
            try:
                target = os.readlink(f"/proc/self/fd/{fd}")
            except OSError:
                continue
            if target.startswith("socket:["):
                out.add(target[8:-1])
        return out

    before = my_socket_inodes()
    a, b = LocalBus("ch"), LocalBus("ch")
    try:
        a.send(msg(1))
        assert drain(b)
        new = my_socket_inodes() - before
        assert len(new) >= 3                       # two listeners and a connection at least
        assert not new & inet_inodes()
    finally:
        a.shutdown()
        b.shutdown()


def test_a_peer_that_sends_and_closes_at_once_loses_nothing(root):
    """A peer that leaves with frames of ours unread makes our next read fail with ECONNRESET before
    its own last frames: those must still be delivered (can.player ends this way)."""
    a, b = LocalBus("ch"), LocalBus("ch")
    b.send(msg(0x10))                       # unread by a when it closes
    for i in range(3):
        a.send(msg(0x20 + i))
    a.shutdown()
    assert [m.arbitration_id for m in drain(b)] == [0x20, 0x21, 0x22]
    b.shutdown()


def test_a_slow_reader_that_also_replies_gets_everything_a_peer_sent_before_it_exited(root):
    """The sender waits for a slow reader (its default send timeout) and exits at once; the reader's
    replies to the gone peer fail, which must not throw away what the peer sent before it left."""
    reader = LocalBus("ch")
    child = subprocess.Popen([sys.executable, "-c", (
        "import can\n"
        "a = can.Bus(interface='crane_local', channel='ch')\n"
        "for i in range(3000):\n"
        "    a.send(can.Message(arbitration_id=0x110, data=i.to_bytes(4, 'little'), is_extended_id=False))\n"
        "assert a.tx_dropped == 0\n"
        "a.shutdown()\n")])
    got = []
    try:
        while (m := reader.recv(2.0)) is not None:
            got.append(int.from_bytes(m.data, "little"))
            reader.send(msg(0x120), timeout=0)
            if len(got) % 100 == 0:
                time.sleep(0.01)                # slower than the sender
        assert child.wait(30) == 0
    finally:
        reader.shutdown()
    assert got == list(range(3000))
