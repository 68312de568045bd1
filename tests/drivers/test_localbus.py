"""The host-local default bus (drivers/localbus.py): delivery, isolation, junk, permissions."""
import os
import socket
import stat
import subprocess
import sys
import time

import can
import pytest

from drivers.localbus import UNSEEN_AFTER_S, LocalBus, bus_root, pack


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


def test_a_frame_read_late_carries_the_time_it_came_not_the_time_it_was_read(root):
    """As SocketCAN's kernel timestamps: a stalled reader (the rig behind its clock) must still see
    when each SYNC came, or it samples the plant at the wrong time."""
    a, b = LocalBus("ch"), LocalBus("ch")
    try:
        b.recv(0.05)                              # b has a's connection
        t_sent = []
        for i in range(3):
            t_sent.append(time.time())
            a.send(msg(0x80 + i, b""))
            time.sleep(0.1)
        got = drain(b)
        t_read = time.time()
        assert [m.arbitration_id for m in got] == [0x80, 0x81, 0x82]
        for m, t in zip(got, t_sent):
            assert 0 <= m.timestamp - t < 0.05, (m.timestamp - t, t_read - m.timestamp)
        t = time.time()
        a.send(can.Message(arbitration_id=1, data=b"", timestamp=12345.0))
        (m,) = drain(b)
        assert 0 <= m.timestamp - t < 0.05, "the sender's own timestamp was taken"
    finally:
        a.shutdown()
        b.shutdown()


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
        intruder.send(b"XL" + pack(msg(6))[2:])                # a whole frame but for its magic
        a.send(msg(0x42))
        got = drain(b)
        assert [m.arbitration_id for m in got] == [0x42]
        assert b.rx_malformed == 5
    finally:
        intruder.close()
        a.shutdown()
        b.shutdown()


@pytest.mark.parametrize("mode", [0o777, 0o770, 0o750, 0o705])
def test_a_folder_other_users_could_write_is_refused(root, mode):
    """Group bits count as much as the others': a group member on a lab PC is another user."""
    os.makedirs(root, mode=0o700)
    os.chmod(root, mode)
    with pytest.raises(can.CanInitializationError, match=f"mode {mode:04o}"):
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


def _join_and_talk(k: int, n: int, t_send: float, t_end: float, out) -> None:
    """A forked node: join, send one frame at t_send, report which of the n others it heard."""
    heard = set()
    try:
        bus = LocalBus("join")
        try:
            while time.monotonic() < t_send:      # on the bus: polling, as the rig and the controller do
                m = bus.recv(0.01)
                if m is not None:
                    heard.add(m.arbitration_id - 0x100)
            bus.send(msg(0x100 + k), timeout=1.0)
            while len(heard) < n - 1 and time.monotonic() < t_end:
                m = bus.recv(0.02)
                if m is not None:
                    heard.add(m.arbitration_id - 0x100)
        finally:
            bus.shutdown()
    finally:
        os.write(out, f"{k} {' '.join(map(str, sorted(heard)))}\n".encode())


def test_twelve_nodes_joining_at_once_all_hear_each_other_in_50_rounds(root):
    """Joining while another node is between bind() and listen() was refused, and the joiner then
    unlinked that node's live socket: 4 of 26 rounds left a node cut off from later joiners."""
    n, rounds, failures = 12, 50, []
    for r in range(rounds):
        rd, wr = os.pipe()
        t0 = time.monotonic()
        t_send = t0 + 0.8                          # every node has joined: open plus its wait for later peers
        pids = []
        for k in range(n):
            pid = os.fork()
            if pid == 0:                          # the child: no pytest machinery, only the bus
                code = 1
                try:
                    os.close(rd)
                    _join_and_talk(k, n, t_send, t_send + 1.5, wr)
                    code = 0
                finally:
                    os._exit(code)
            pids.append(pid)
        os.close(wr)
        for pid in pids:
            os.waitpid(pid, 0)
        with os.fdopen(rd) as f:
            lines = f.read().split("\n")
        heard = {int(s.split()[0]): set(map(int, s.split()[1:])) for s in lines if s}
        missing = {k: sorted(set(range(n)) - {k} - heard.get(k, set())) for k in range(n)}
        missing = {k: v for k, v in missing.items() if v or k not in heard}
        if missing:
            failures.append((r, missing))
        assert not os.listdir(root / "join"), f"round {r}: sockets left behind"
    assert not failures, f"{len(failures)} of {rounds} rounds had a node not hearing others: {failures[:3]}"


def test_a_socket_path_at_the_unix_limit_still_joins(tmp_path, monkeypatch):
    """The name a socket is bound under while it joins is no longer than its final name (a longer
    one broke buses whose final path fitted the 107-byte limit)."""
    channel = "c"
    base = str(tmp_path / "b")
    name_len = len(f"{os.getpid():010d}-0000.sock")
    pad = 107 - (len(base) + 1 + len(channel) + 1 + name_len)     # <root>/<channel>/<name> = 107 bytes
    assert pad > 0
    root = base + "x" * pad
    monkeypatch.setenv("HIL_LOCALBUS_DIR", root)
    a, b = LocalBus(channel), LocalBus(channel)
    try:
        assert len(a.path) <= 107 and len(b.path) <= 107
        a.send(msg(0x123))
        assert [m.arbitration_id for m in drain(b)] == [0x123]
    finally:
        a.shutdown()
        b.shutdown()


HIDDEN_NODE = """
import socket, sys, time
s = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
s.connect(sys.argv[1])
try:
    s.send(bytes.fromhex(sys.argv[2]))
    print("sent", flush=True)
except OSError:                 # the node already closed the connection
    print("closed", flush=True)
time.sleep(float(sys.argv[3]))
"""


def test_a_node_that_is_not_listed_is_refused_and_none_of_its_frames_arrive(root):
    """A process that connects to one node without a socket of its own in the folder (so no other
    node could connect to it) is a hidden node: refused unread, counted, its pid named."""
    bus = LocalBus("ch")
    try:
        p = subprocess.Popen([sys.executable, "-c", HIDDEN_NODE, bus.path, pack(msg(0x201, b"\x0f\x00")).hex(), "3"],
                             stdout=subprocess.PIPE, text=True)
        try:
            assert p.stdout.readline().strip() in ("sent", "closed")
            assert drain(bus, 0.3) == []
            assert bus.refused_peers == 1 and bus.refused_pids == [p.pid]
        finally:
            p.kill()
            p.wait()
    finally:
        bus.shutdown()


LISTED_NODE_TALKING_TO_ONE = """
import os, socket, sys, time
folder, target = sys.argv[1], sys.argv[2]
me = os.path.join(folder, f"{os.getpid():010d}-0000.sock")
l = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
l.bind(me); l.listen(4)                      # listed, as a LocalBus is, but it connects to one node only
s = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
s.connect(target)
s.send(b"CH\x01")                            # its hello, as a LocalBus sends it
s.send(bytes.fromhex(sys.argv[3]))
print("sent", flush=True)
time.sleep(30)
"""


def test_a_listed_node_that_talks_to_one_node_only_is_named_by_the_others(root):
    """On a point-to-point bus a node can send to the rig and skip the controller: every node it has
    not connected to names it (the controller refuses to start or stops on it), the node it talks to
    does not."""
    ctl, rig = LocalBus("ch"), LocalBus("ch")      # stand-ins: only their connections matter here
    p = subprocess.Popen([sys.executable, "-c", LISTED_NODE_TALKING_TO_ONE, str(root / "ch"), rig.path,
                          pack(msg(0x201, b"\x0f\x00")).hex()], stdout=subprocess.PIPE, text=True)
    try:
        assert p.stdout.readline().strip() == "sent"
        assert [m.arbitration_id for m in drain(rig, 0.3)] == [0x201]      # listed: accepted
        assert ctl.unseen_peers() is None               # not yet: a joining node gets UNSEEN_AFTER_S
        deadline = time.monotonic() + 10
        while ctl.unseen_peers() is None and time.monotonic() < deadline:
            drain(ctl, 0.05)
            drain(rig, 0.05)
        seen = ctl.unseen_peers()
        assert seen is not None and f"pid {p.pid} (" in seen and "python" in seen, seen   # with its command
        assert rig.unseen_peers() is None               # it said hello to the rig
        assert ctl.refused_peers == 0 and rig.rx_malformed == 0
    finally:
        p.kill()
        p.wait()
        ctl.shutdown()
        rig.shutdown()
    # once it is gone it is no longer named (its socket file may stay behind)
    fresh = LocalBus("ch")
    try:
        end = time.monotonic() + UNSEEN_AFTER_S + 0.5
        while time.monotonic() < end:
            drain(fresh, 0.1)
        assert fresh.unseen_peers() is None
    finally:
        fresh.shutdown()


def test_nodes_that_join_normally_are_never_unseen(root):
    buses = [LocalBus("ch") for _ in range(4)]
    try:
        end = time.monotonic() + UNSEEN_AFTER_S + 0.6
        while time.monotonic() < end:
            for b in buses:
                drain(b, 0.02)
        assert [b.unseen_peers() for b in buses] == [None] * 4
        assert sum(b.refused_peers for b in buses) == 0
    finally:
        for b in buses:
            b.shutdown()


def test_a_node_killed_and_not_yet_reaped_is_not_unseen(root):
    """kill -9 leaves the socket file and, until its parent reaps it, a zombie with that pid: it can
    send nothing, so it is not a hidden node (a CI run stopped a rig-dies test on it)."""
    bus = LocalBus("ch")
    code = ("import sys, time\nfrom drivers.localbus import LocalBus\nb = LocalBus('ch')\n"
            "print('up', flush=True)\ntime.sleep(60)\n")
    p = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True,
                         cwd=os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))))
    try:
        assert p.stdout.readline().strip() == "up"
        drain(bus, 0.2)
        p.kill()                                  # not waited for: a zombie
        end = time.monotonic() + UNSEEN_AFTER_S + 0.5
        while time.monotonic() < end:
            drain(bus, 0.1)
        assert open(f"/proc/{p.pid}/stat").read().split(") ")[1][0] == "Z"
        assert any(n.startswith(f"{p.pid:010d}-") for n in os.listdir(root / "ch"))      # its socket stayed
        assert bus.unseen_peers() is None
    finally:
        p.kill()
        p.wait()
        bus.shutdown()


def test_a_bus_opened_with_descriptors_past_1024_still_greets_and_hears(root):
    """A long-lived process (a test session, a GUI) gets descriptors >= 1024, which select() refuses:
    a bus opened there never accepted nor greeted anyone, and other nodes refused to start beside it
    as a hidden node (7 tests of one CI run, 2026-12-22). poll() has no such limit."""
    import os
    held = []
    a = b = None
    try:
        while not held or held[-1] < 1100:
            held.append(os.open(os.devnull, os.O_RDONLY))
        a = LocalBus("ch")
        b = LocalBus("ch")
        assert a._listener.fileno() > 1024
        end = time.monotonic() + 3.0                              # a never reads: its acceptor greets b
        while b.unseen_peers(grace_s=0.0) and time.monotonic() < end:
            b.recv(0.05)
        assert b.unseen_peers(grace_s=0.0) is None
        b.send(can.Message(arbitration_id=0x110, data=b"\x01", is_extended_id=False))
        got = a.recv(2.0)
        assert got is not None and got.arbitration_id == 0x110
    finally:
        for bus in (a, b):
            if bus is not None:
                bus.shutdown()
        for fd in held:
            os.close(fd)
