"""`crane_local`: a python-can interface that only processes of this user on this host can reach.

Why not udp_multicast: python-can binds its UDP socket to 0.0.0.0:<port>, so any datagram from the
LAN reaches it (hop limit 0 only limits what this host *sends*), and one junk datagram makes
`recv()` raise. This bus opens no network socket at all:

- every bus instance listens on one Unix SOCK_SEQPACKET socket `<root>/<channel>/<pid>-<n>.sock`
  and holds one connection to every other instance in that channel folder (message boundaries
  kept, and no 10-datagram queue limit as Unix datagram sockets have);
- `<root>` (``$HIL_LOCALBUS_DIR``, else ``$XDG_RUNTIME_DIR/crane-hil-bus``, else
  ``/tmp/crane-hil-bus-<uid>``) and the channel folder are mode 0700 and owned by this user
  (refused otherwise), so only this user's processes (and root) can send;
- `send()` writes the frame to every connection; a peer whose buffer is full is waited for up to
  the send timeout (0 for the real-time processes: a stopped peer never blocks them), then that
  copy is dropped and counted in `tx_dropped`;
- a socket never receives its own frames (SocketCAN's default), and a datagram that is not a
  well-formed frame is counted in `rx_malformed` and skipped, never raised;
- joining: a new socket is bound and listening before it appears under its name (renamed into
  place), and a refused peer's socket is removed only when its process is gone; a new instance
  connects at once to the instances with earlier names, and waits up to 2 * RELIST_S for those
  with later names (they list the folder every RELIST_S, while they poll) to connect to it.
  A frame sent before a peer has connected does not reach that peer (a node not yet on the wire).
- no hidden nodes: a connection is accepted only from a process that has a socket listed in the
  folder (its pid, by SO_PEERCRED) and runs as this user; others are closed unread and counted in
  `refused_peers`. Both ends of a new connection send a hello datagram first; a listed node from
  which this one has no hello within UNSEEN_AFTER_S (not connected, or connected and never reading)
  is named by `unseen_peers()`: on a point-to-point bus such a node could talk to the rig unheard by
  the controller (CAN itself is a broadcast medium), so the controller refuses to start or stops.
  A thread per bus accepts connections as they come (it wakes for nothing else), so a node that is
  open but not reading still answers, as a CAN node hears the bus whether or not it reads.
  (A process of this user written to fake all of this could still send to one node only; that
  user can also ptrace the controller: the bus guards against mistakes and other users.)

Use it as any python-can interface: ``can.Bus(interface="crane_local", channel="crane")``,
``python -m can.logger -i crane_local -c crane`` (registered as a ``can.interface`` entry point).
``HIL_LOCALBUS_DEBUG=1`` prints each bus's send and drop counts when it shuts down.
"""
from __future__ import annotations

import itertools
import os
import re
import select
import socket
import stat
import struct
import sys
import threading
import time

import can

DEFAULT_CHANNEL = "crane"
_CHANNEL_RE = re.compile(r"^[A-Za-z0-9_.-]{1,64}$")
# magic, version, flags, dlc, arbitration id, timestamp [s]; then `dlc` data bytes
_HEAD = struct.Struct("<2sBBBId")
_MAGIC, _VERSION = b"CL", 1
_HELLO = b"CH\x01"               # the first datagram on each new connection, both ways
_EXT, _RTR, _ERR, _FD, _BRS, _ESI = 1, 2, 4, 8, 16, 32
_instances = itertools.count()
MAX_SEND_WAIT_S = 1.0
RELIST_S = 0.25
LOOK_S = 0.005                    # how often send/recv look for peers that came (the listener wakes recv too)
# a listed node not connected to us after this long is unseen: a joining node connects to the earlier
# ones at once and the earlier ones list the folder every RELIST_S; 2 s leaves a busy host room
UNSEEN_AFTER_S = 2.0
_UCRED = struct.Struct("3i")      # struct ucred: pid, uid, gid (SO_PEERCRED)


def _wait(read=(), write=(), timeout: float | None = None) -> set[int]:
    """The descriptors ready to read or write within `timeout` s (None: no limit). poll(), not
    select(): select() refuses descriptors >= 1024 (FD_SETSIZE), which a long-lived process (a test
    session, a GUI that opens many buses) reaches; a bus opened there then never greeted anyone."""
    p = select.poll()
    fds = {}
    for f in read:
        fd = f if isinstance(f, int) else f.fileno()
        fds[fd] = fds.get(fd, 0) | select.POLLIN
    for f in write:
        fd = f if isinstance(f, int) else f.fileno()
        fds[fd] = fds.get(fd, 0) | select.POLLOUT
    for fd, ev in fds.items():
        p.register(fd, ev)
    return {fd for fd, _ in p.poll(None if timeout is None else max(0.0, timeout) * 1000.0)}


def bus_root() -> str:
    d = os.environ.get("HIL_LOCALBUS_DIR")
    if d:
        return d
    run = os.environ.get("XDG_RUNTIME_DIR")
    if run and os.path.isdir(run):
        return os.path.join(run, "crane-hil-bus")
    return f"/tmp/crane-hil-bus-{os.getuid()}"


def _private_dir(path: str) -> None:
    """Create `path` mode 0700, or check that an existing one is ours and 0700 (else refuse)."""
    try:
        os.mkdir(path, 0o700)
    except FileExistsError:
        pass
    st = os.lstat(path)
    if not stat.S_ISDIR(st.st_mode):
        raise can.CanInitializationError(f"crane_local: {path} exists and is not a directory")
    if st.st_uid != os.getuid():
        raise can.CanInitializationError(f"crane_local: {path} belongs to uid {st.st_uid}, not to this user "
                                         f"({os.getuid()}): refusing a bus another user controls")
    if st.st_mode & 0o077:
        raise can.CanInitializationError(f"crane_local: {path} has mode {stat.S_IMODE(st.st_mode):04o}; "
                                         "it must be 0700 so no other user can send on the bus")


def _pid_alive(sock_name: str) -> bool:
    """Whether the process in a socket's name `<pid>-<n>.sock` still runs (a name not ours: yes)."""
    try:
        pid = int(sock_name.split("-", 1)[0])
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except (ValueError, OSError):
        return True
    return True


def _pid_running(pid: int) -> bool:
    """Whether process `pid` exists and is not a zombie (killed, not yet reaped by its parent: its
    socket file stays, but it can send nothing)."""
    try:
        with open(f"/proc/{pid}/stat", "rb") as f:
            stat_line = f.read(512)
        return stat_line[stat_line.rindex(b")") + 2:][:1] not in (b"Z", b"X")
    except (OSError, ValueError):
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return False
        except OSError:
            return True
        return True


def _peer_cred(c: socket.socket) -> tuple[int, int]:
    """(pid, uid) of the process at the other end of a Unix socket; (-1, -1) where unknown."""
    try:
        pid, uid, _ = _UCRED.unpack(c.getsockopt(socket.SOL_SOCKET, socket.SO_PEERCRED, _UCRED.size))
        return pid, uid
    except (OSError, AttributeError, struct.error):
        return -1, -1


def _peer_pid(c: socket.socket) -> int:
    return _peer_cred(c)[0]


def _command_line(pid: int) -> str:
    try:
        with open(f"/proc/{pid}/cmdline", "rb") as f:
            return f.read(300).replace(b"\0", b" ").decode(errors="replace").strip() or "?"
    except OSError:
        return "?"


_SO_TIMESTAMP = getattr(socket, "SO_TIMESTAMP", 29)     # Linux; struct timeval in SCM_TIMESTAMP
_TIMEVAL = struct.Struct("@ll")
_ANC_SPACE = socket.CMSG_SPACE(_TIMEVAL.size)


def _kernel_time(anc) -> float:
    """The kernel's time of a received frame: when the sender queued it to this socket (a stalled
    reader still sees when the frame came, as on SocketCAN); the time of reading where it is absent."""
    for level, kind, data in anc:
        if level == socket.SOL_SOCKET and kind == _SO_TIMESTAMP and len(data) >= _TIMEVAL.size:
            sec, usec = _TIMEVAL.unpack_from(data)
            return sec + usec * 1e-6
    return time.time()


def pack(msg: can.Message) -> bytes:
    flags = ((_EXT if msg.is_extended_id else 0) | (_RTR if msg.is_remote_frame else 0)
             | (_ERR if msg.is_error_frame else 0) | (_FD if msg.is_fd else 0)
             | (_BRS if msg.bitrate_switch else 0) | (_ESI if msg.error_state_indicator else 0))
    data = bytes(msg.data or b"")
    return _HEAD.pack(_MAGIC, _VERSION, flags, len(data), msg.arbitration_id, msg.timestamp or time.time()) + data


def unpack(buf: bytes, channel: str) -> can.Message | None:
    """The frame in `buf`, or None if it is not a well-formed crane_local frame."""
    if len(buf) < _HEAD.size:
        return None
    magic, version, flags, dlc, can_id, ts = _HEAD.unpack_from(buf)
    data = buf[_HEAD.size:]
    ext, fd = bool(flags & _EXT), bool(flags & _FD)
    if (magic != _MAGIC or version != _VERSION or flags & ~0x3F or dlc != len(data)
            or dlc > (64 if fd else 8) or can_id > (0x1FFFFFFF if ext else 0x7FF) or ts != ts):
        return None
    return can.Message(timestamp=ts, arbitration_id=can_id, is_extended_id=ext,
                       is_remote_frame=bool(flags & _RTR), is_error_frame=bool(flags & _ERR), is_fd=fd,
                       bitrate_switch=bool(flags & _BRS), error_state_indicator=bool(flags & _ESI),
                       dlc=dlc, data=data, channel=channel, check=False)


class LocalBus(can.BusABC):
    """A CAN bus between this user's processes on this host (see the module docstring)."""

    def __init__(self, channel: str | None = None, can_filters=None, receive_own_messages: bool = False,
                 **kwargs) -> None:
        channel = str(channel or DEFAULT_CHANNEL)
        if not _CHANNEL_RE.match(channel):
            raise can.CanInitializationError(f"crane_local: channel {channel!r}: use 1-64 of A-Z a-z 0-9 _ . -")
        self.channel = channel
        self.channel_info = f"crane_local:{channel}"
        self.receive_own_messages = receive_own_messages
        root = bus_root()
        try:
            _private_dir(root)
            self.dir = os.path.join(root, channel)
            _private_dir(self.dir)
        except OSError as exc:
            raise can.CanInitializationError(f"crane_local: cannot use bus folder {root}: {exc}") from exc
        self.name = f"{os.getpid():010d}-{next(_instances):04d}.sock"
        self.path = os.path.join(self.dir, self.name)
        self._listener = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
        # bound under a name peers do not list, listening, then renamed into place: a peer that
        # connected between bind() and listen() was refused and took the live socket for a stale one
        tmp = os.path.join(self.dir, f".{self.name[:-len('.sock')]}.j")     # no longer than the final path
        try:
            self._listener.bind(tmp)
            self._listener.listen(64)
            os.rename(tmp, self.path)
        except OSError as exc:
            self._listener.close()
            for f in (tmp, self.path):
                try:
                    os.unlink(f)
                except OSError:
                    pass
            raise can.CanInitializationError(f"crane_local: cannot bind {self.path}: {exc}") from exc
        self._listener.setblocking(False)
        self._conns: dict[str, socket.socket] = {}   # peer name (or "in-<fd>" for accepted) -> connection
        self._conn_pid: dict[str, int] = {}           # connection key -> the peer's pid (SO_PEERCRED)
        self._greeted: set[str] = set()               # connections whose peer's hello came
        self._listed_since: dict[str, float] = {}     # other listed names -> when this bus first saw them
        self.refused_peers = 0    # connections from a process with no listed socket, or another user: closed
        self.refused_pids: list[int] = []             # their pids (the first 16)
        self._peer_gone: set[str] = set()             # peers that cannot take frames any more
        self._dir_mtime = -1
        self._next_list = 0.0
        self._next_look = 0.0
        self._own: list[can.Message] = []
        self.tx_frames = 0
        self.tx_dropped = 0       # frame copies a peer could not take (its buffer full: it is stalled)
        self.rx_malformed = 0     # datagrams that were not frames: skipped
        self._closed = False
        self._accept_lock = threading.Lock()
        self._refresh_peers()
        self._await_later_peers()
        super().__init__(channel=channel, can_filters=can_filters, **kwargs)
        self._wake_r, self._wake_w = os.pipe()
        self._acceptor = threading.Thread(target=self._accept_loop, name=f"crane_local accept {self.name}", daemon=True)
        self._acceptor.start()

    def _accept_loop(self) -> None:
        while not self._closed:
            try:
                ready = _wait([self._listener, self._wake_r])
            except (OSError, ValueError):
                return
            if self._closed or self._wake_r in ready:
                return
            self._accept()

    def _await_later_peers(self) -> None:
        """Peers with later names connect to us at their next listing (<= RELIST_S): wait for them,
        briefly, so a frame sent right after opening reaches every node already on the bus."""
        try:
            later = sum(1 for n in os.listdir(self.dir) if n.endswith(".sock") and n > self.name)
        except OSError:
            return
        deadline = time.monotonic() + 2 * RELIST_S
        while later and time.monotonic() < deadline:
            _wait([self._listener], timeout=0.02)
            self._accept()
            if sum(1 for k in self._conns if k.startswith("in-")) >= later:
                return

    # -- peers: one SEQPACKET connection per pair (the later name connects to the earlier) --------
    def _refresh_peers(self) -> None:
        now = time.monotonic()
        self._accept()                    # peers that connected to us: at once, so no frame misses them
        if now < self._next_look:
            return                        # the folder at most every LOOK_S (a stat costs ~10 us a frame)
        self._next_look = now + LOOK_S
        try:
            mtime = os.stat(self.dir).st_mtime_ns
        except OSError:
            return
        now = time.monotonic()
        # the folder's mtime says when a peer came or went; it has coarse (timer-tick) resolution,
        # so the folder is listed again every RELIST_S s in any case
        if mtime == self._dir_mtime and now < self._next_list:
            return
        self._dir_mtime, self._next_list = mtime, now + RELIST_S
        try:
            listed = sorted(n for n in os.listdir(self.dir) if n.endswith(".sock") and n != self.name)
        except OSError:
            return
        self._listed_since = {n: self._listed_since.get(n, now) for n in listed}
        for n in listed:
            if n in self._conns or n > self.name:
                continue
            c = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
            try:
                c.connect(os.path.join(self.dir, n))
            except (ConnectionRefusedError, FileNotFoundError):
                c.close()
                if not _pid_alive(n):      # a process that ended without unlinking its socket
                    try:
                        os.unlink(os.path.join(self.dir, n))
                    except OSError:
                        pass
                continue
            except OSError:
                c.close()
                self._dir_mtime = -1      # e.g. its backlog is full: try again next time
                continue
            c.setblocking(False)
            self._grow_buffers(c)
            self._conns[n] = c
            self._conn_pid[n] = _peer_pid(c)
            self._hello(c)

    @staticmethod
    def _grow_buffers(c: socket.socket) -> None:
        for opt in (socket.SO_SNDBUF, socket.SO_RCVBUF):
            try:
                c.setsockopt(socket.SOL_SOCKET, opt, 1 << 20)
            except OSError:
                pass
        try:    # the kernel stamps each frame when it is queued to us, as SocketCAN does
            c.setsockopt(socket.SOL_SOCKET, _SO_TIMESTAMP, 1)
        except OSError:
            pass

    def _accept(self) -> None:
        with self._accept_lock:            # the acceptor thread and recv/send both call this
            self._accept_locked()

    def _accept_locked(self) -> None:
        while True:
            try:
                c, _ = self._listener.accept()
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                return
            pid, uid = _peer_cred(c)
            if uid not in (os.getuid(), 0) or not self._is_listed(pid):
                c.close()          # unread: a hidden node (connected to some nodes, unseen by others)
                self.refused_peers += 1
                if len(self.refused_pids) < 16:
                    self.refused_pids.append(pid)
                continue
            c.setblocking(False)
            self._grow_buffers(c)
            key = f"in-{c.fileno()}"
            self._conns[key] = c
            self._conn_pid[key] = pid
            self._hello(c)

    @staticmethod
    def _hello(c: socket.socket) -> None:
        try:
            c.send(_HELLO)         # a new connection's buffer is empty: this does not block
        except OSError:
            pass

    def _is_listed(self, pid: int) -> bool:
        """Whether process `pid` has a socket in the folder: every bus instance is listed before it
        connects to anyone (bound, listening, renamed into place), so a connection from a process
        that is not listed comes from something other than a LocalBus."""
        prefix = f"{pid:010d}-"
        try:
            return any(n.startswith(prefix) and n.endswith(".sock") for n in os.listdir(self.dir))
        except OSError:
            return False

    def unseen_peers(self, grace_s: float = UNSEEN_AFTER_S) -> str | None:
        """The listed nodes that have not connected to this one within `grace_s` of being listed
        (each with its command line), or None. Such a node can send to other nodes frames this one
        never sees."""
        self._refresh_peers()
        now = time.monotonic()
        pids = {self._conn_pid.get(k) for k in self._greeted}
        out = []
        for n, since in self._listed_since.items():
            pid = int(n.split("-", 1)[0]) if n.split("-", 1)[0].isdigit() else -1
            if pid <= 0 or pid in pids or now - since < grace_s or not _pid_running(pid):
                continue
            out.append(f"pid {pid} ({_command_line(pid)}) listed as {n}")
        return "; ".join(out) or None

    def _drop(self, key: str) -> None:
        self._peer_gone.discard(key)
        self._conn_pid.pop(key, None)
        self._greeted.discard(key)
        c = self._conns.pop(key, None)
        if c is not None:
            c.close()

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        """Deliver to every peer. A peer whose buffer is full (it is stalled, or slower than us) is
        waited for up to `timeout` s (None: up to MAX_SEND_WAIT_S, so a stopped peer cannot hang
        a tool such as can.player), then that copy is dropped and counted in `tx_dropped`.
        Real-time senders pass timeout=0: never wait."""
        if self._closed:
            raise can.CanOperationError("crane_local: bus is shut down")
        buf = pack(msg)
        self._refresh_peers()
        wait = MAX_SEND_WAIT_S if timeout is None else max(0.0, timeout)
        deadline = time.monotonic() + wait
        for key, c in list(self._conns.items()):
            if key in self._peer_gone:
                continue
            while True:
                try:
                    c.send(buf)
                    break
                except (BlockingIOError, InterruptedError):
                    left = deadline - time.monotonic()
                    if left <= 0:
                        self.tx_dropped += 1
                        break
                    _wait(write=[c], timeout=left)
                except OSError:           # the peer ended; what it sent before is still ours to read:
                    self._peer_gone.add(key)   # the connection closes at its end-of-file
                    break
        self.tx_frames += 1
        if self.receive_own_messages:
            self._own.append(pack_copy(msg, self.channel))

    def _recv_internal(self, timeout: float | None):
        if self._own:
            return self._own.pop(0), False
        end = None if timeout is None else time.monotonic() + timeout
        while True:
            self._refresh_peers()
            for key, c in list(self._conns.items()):
                try:
                    buf, anc, _, _ = c.recvmsg(4096, _ANC_SPACE)
                except (BlockingIOError, InterruptedError):
                    continue
                except ConnectionResetError:
                    # the peer closed with frames of ours unread; frames it sent before closing are
                    # still queued here and come next (dropping now would lose its last frames)
                    try:
                        buf, anc, _, _ = c.recvmsg(4096, _ANC_SPACE)
                    except (BlockingIOError, InterruptedError):
                        continue
                    except OSError:
                        self._drop(key)
                        continue
                except OSError:
                    self._drop(key)
                    continue
                if not buf:
                    self._drop(key)       # orderly close by the peer
                    continue
                msg = unpack(buf, self.channel)
                if msg is None:
                    if buf == _HELLO:
                        self._greeted.add(key)
                    else:
                        self.rx_malformed += 1
                    continue
                msg.timestamp = _kernel_time(anc)   # when it reached us, as SocketCAN reports it
                msg.is_rx = True
                return msg, False
            wait = None if end is None else end - time.monotonic()
            if wait is not None and wait <= 0:
                return None, False
            if wait is None or wait > 0.02:
                wait = 0.02               # look for new peers in the folder now and then
            try:
                _wait([self._listener, *self._conns.values()], timeout=wait)
            except (InterruptedError, ValueError, OSError):
                pass
            self._accept()

    def fileno(self) -> int:
        return -1   # several sockets: python-can's Notifier polls with recv(timeout) instead

    def shutdown(self) -> None:
        if self._closed:
            return
        self._closed = True
        if os.environ.get("HIL_LOCALBUS_DEBUG"):
            print(f"localbus {self.name}: tx {self.tx_frames} dropped {self.tx_dropped} conns {sorted(self._conns)} "
                  f"gone {sorted(self._peer_gone)}", file=sys.stderr, flush=True)
        super().shutdown()
        try:
            os.unlink(self.path)
        except OSError:
            pass
        if getattr(self, "_acceptor", None) is not None:     # (absent if __init__ failed before it)
            try:
                os.write(self._wake_w, b"x")
            except OSError:
                pass
            self._acceptor.join(timeout=1.0)
            for fd in (self._wake_r, self._wake_w):
                os.close(fd)
        for key in list(self._conns):
            self._drop(key)
        self._listener.close()

    @staticmethod
    def _detect_available_configs():
        return [{"interface": "crane_local", "channel": DEFAULT_CHANNEL}]


def pack_copy(msg: can.Message, channel: str) -> can.Message:
    out = unpack(pack(msg), channel)
    out.is_rx = False
    return out
