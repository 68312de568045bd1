"""The device interface: what the control loop and the safety supervisor see instead of CAN frames.

Like ros2_control's hardware interface: backends turn frames into a typed `Reading` (SI units,
each sample with its validity and arrival time) and a typed `DriveCommand` into frames. The loop
never sees an identifier, a counter or a status bit. A `DeviceSet` joins the backends that serve
one rig on one bus (e.g. a CiA 402 drive + a DBC-described PSD node) and routes each received
frame to the backend that owns its identifier.

Backends are chosen by name in the TOML (`[device] drive = "...", sway_sensor = "..."`) through
`BACKENDS`, the way python-can chooses interfaces; adding one is its module plus a line there.
Nothing here raises on a bad frame: backends reject and count, the supervisor decides.
"""
from __future__ import annotations

import enum
import importlib
import math
import time
from collections import deque
from dataclasses import dataclass, field

import can

from drivers.bus import ReceiveErrors

# name -> (module, class, the roles it can serve); imported only when chosen
BACKENDS: dict[str, tuple[str, str, tuple[str, ...]]] = {
    "protocol_v1": ("drivers.protocol_v1.device", "ProtocolV1Device", ("drive", "sway_sensor")),
    "cia402": ("drivers.cia402.device", "Cia402Drive", ("drive",)),
    "dbc": ("drivers.dbc_sensor", "DbcSensor", ("sway_sensor",)),
}


class DriveState(enum.Enum):
    UNKNOWN = "unknown"        # nothing heard from the drive yet
    DISABLED = "disabled"      # no torque (CiA 402: switch on disabled / ready / switched on)
    ENABLED = "enabled"        # following the current command (CiA 402: operation enabled)
    STOPPING = "stopping"      # quick stop active
    FAULT = "fault"


@dataclass(slots=True)
class Sample:
    """The latest valid value of one measured quantity."""
    value: float = math.nan    # SI [rad]
    valid: bool = False        # the sensor says the value is good (PSD: light spot seen)
    t: float = -math.inf       # monotonic arrival time of the latest frame carrying it [s]
    seq: int = -1              # sample number: advances by the sample periods between two samples
    period: float = 0.001      # the sensor's nominal sample period [s] (plausibility, silence)
    count: int = 0             # frames that carried it
    t_sample: float = -math.inf  # when it was sampled [s]: the SYNC it answers, else its arrival
    sync_driven: bool = False  # sampled on SYNC: silent only if a SYNC goes unanswered
    # send times of unanswered SYNCs: room for the longest sensor timeout (1 s) at 10 kHz, so the
    # oldest one, which the silence is measured from, is never pushed out (at 64 the check was off)
    pending: deque = field(default_factory=lambda: deque(maxlen=16384))
    rejected_since: str | None = None   # frames of this sensor rejected since its last good one, and why

    def age(self, now: float) -> float:
        """How old the latest sample is [s]."""
        return now - self.t

    def silence(self, now: float) -> float:
        """How long the sensor has owed a sample [s]: since its latest one, or, on SYNC, since the first
        SYNC it has not answered (a late controller cycle is not a silent sensor)."""
        if self.sync_driven:
            return now - self.pending[0] if self.pending else 0.0
        return now - self.t

    def put(self, value: float, valid: bool, now: float, seq: int) -> None:
        # an answer on SYNC was sampled when that SYNC went out (answers come in the order of the
        # SYNCs; a counter step of n means n - 1 answers were lost): arrival time is a poor proxy
        # when the reader itself was late
        t_sample = now
        for _ in range(max(1, seq - self.seq) if self.count else 1):
            if not self.pending:
                break
            t_sample = self.pending.popleft()
        self.value, self.valid, self.t, self.seq, self.t_sample = value, valid, now, seq, t_sample
        self.count += 1


@dataclass(slots=True)
class Reading:
    """Everything the loop and the supervisor need about the rig, in SI units."""
    crank_angle: Sample = field(default_factory=Sample)      # crank (drive output) angle q [rad]
    sway_angle: Sample = field(default_factory=Sample)       # theta [rad]
    drive_state: DriveState = DriveState.UNKNOWN
    fault: str | None = None          # the drive's fault code/text while drive_state is FAULT
    measured_current: float = math.nan  # [A], where the hardware reports one
    answered: int | None = None       # token of the latest command the drive reports applied (lockstep, latency)
    answered_t: float = math.nan      # bus timestamp of the frame that reported it [s]
    alarm: str | None = None          # a device-level reason to stop (replay, second sender, sensor range...)


@dataclass(frozen=True, slots=True)
class DriveCommand:
    current: float = 0.0       # motor current command [A]
    enable: bool = False
    quick_stop: bool = False
    fault_reset: bool = False

    @property
    def is_stop(self) -> bool:
        return self.quick_stop or not self.enable


DISABLE = DriveCommand()
QUICK_STOP = DriveCommand(quick_stop=True)


class Port:
    """The bus as a backend sends on it: never raises, counts failures (a real-time sender never waits)."""

    def __init__(self, bus: can.BusABC):
        self.bus = bus
        self.send_errors = 0
        self.last_send_error: str | None = None

    def send(self, can_id: int, data: bytes, extended: bool = False) -> bool:
        try:
            self.bus.send(can.Message(arbitration_id=can_id, data=data, is_extended_id=extended), timeout=0.0)
            return True
        except (can.CanError, OSError, ValueError) as exc:
            self.send_errors += 1
            self.last_send_error = f"{type(exc).__name__}: {exc}"
            return False


class Device:
    """A backend (its roles are in BACKENDS). `rx_ids`: the identifiers it owns (11-bit; extended ids
    as id | EXTENDED). Lifecycle: start() once before the loop (may block: NMT, SDO), then handle()
    per frame and update() per cycle, command() for drives, stop() on every exit path."""

    name = "device"                      # its key in BACKENDS
    rx_ids: frozenset[int] = frozenset()
    master_ids: frozenset[int] = frozenset()   # what only this controller sends (drive commands, NMT, ...)
    sampled_on_sync = True               # with [device.sync]: its samples answer SYNC (else: its own clock)

    def start(self, deadline: float) -> None:
        """Bring-up before the loop (configure the node); raise DeviceError naming what failed."""

    def handle(self, msg: can.Message, now: float) -> None:
        raise NotImplementedError

    def update(self, r: Reading, roles: frozenset[str], now: float) -> None:
        """Write the quantities of `roles` this backend serves into `r` (`now`: monotonic [s])."""
        raise NotImplementedError

    def command(self, cmd: DriveCommand, cycle: int) -> int | None:
        """Send one drive command; returns the token `Reading.answered` shows once applied."""
        raise NotImplementedError(f"{type(self).__name__} is not a drive")

    def on_sync(self) -> None:
        """A SYNC was sent: backends that sample on SYNC note it."""

    @classmethod
    def measurement_model(cls, exp) -> dict:
        """How this backend quantises what it carries, for the offline simulator to see the same values:
        {"crank_angle": f(q [rad]) -> rad, "current": f(A) -> A applied, "sway_angle": f(rad) -> rad}
        for the roles it serves."""
        return {}

    def forget_sequences(self) -> None:
        """Frames were knowingly skipped: follow counters afresh."""

    def stop_wait_s(self) -> float:
        """Drives: how long the stop may hold a quick stop for the drive's ramp to end [s]. 0: the
        drive ramps down on its own once told (protocol v1 leaves ENABLED at the first QUICK_STOP),
        so one QUICK_STOP and then the disable are sent."""
        return 0.0

    def stopped(self) -> bool:
        """Drives: the quick stop has ended (the axis is at rest or the drive disabled itself)."""
        return False

    def stop(self) -> None:
        """Leave the node safe (drives: disabled). Must not raise."""

    def stats(self) -> dict:
        return {}


class DeviceError(Exception):
    """A backend could not be configured or brought up; the message names the setting or the node."""


EXTENDED = 1 << 31
HIDDEN_WAIT_S = 1.0       # start-up waits at most this long for a listed node to connect to the controller
MASTER_LISTEN_S = 0.3     # start-up listens this long for another master (at 1 kHz: ~300 of its frames)
# linux/can/error.h: error frame classes (in the identifier) and controller status (data byte 1)
CAN_ERR_CRTL, CAN_ERR_BUSOFF = 0x004, 0x040
CAN_ERR_CRTL_RX_PASSIVE, CAN_ERR_CRTL_TX_PASSIVE = 0x10, 0x20


def rad_per_count(counts_per_rev: int, gear_ratio: float) -> float:
    """Crank angle per encoder count [rad]: the one counts->rad conversion (encoder on the motor shaft,
    `gear_ratio` motor turns per crank turn)."""
    return 2.0 * math.pi / (counts_per_rev * gear_ratio)


def backend_class(name: str, role: str, field_name: str) -> type[Device]:
    from controller.errors import ConfigError
    if name not in BACKENDS:
        raise ConfigError(f"{field_name} = {name!r}: unknown device backend (known: {', '.join(sorted(BACKENDS))})")
    module, cls_name, roles = BACKENDS[name]
    if role not in roles:
        raise ConfigError(f"{field_name} = {name!r}: this backend cannot serve as {role} "
                          f"(it serves: {', '.join(roles)})")
    return getattr(importlib.import_module(module), cls_name)


def open_devices(bus: can.BusABC, exp, lockstep: bool = False) -> "DeviceSet":
    """The backends `exp.device` names, on `bus` (one object when one backend serves both roles)."""
    cfg = exp.device
    port = Port(bus)
    drive_cls = backend_class(cfg.drive, "drive", "device.drive")
    sensor_cls = backend_class(cfg.sway_sensor, "sway_sensor", "device.sway_sensor")
    drive = drive_cls(exp, port, lockstep)
    sensor = drive if sensor_cls is drive_cls else sensor_cls(exp, port, lockstep)
    ds = DeviceSet(bus, drive, sensor, port)
    ds.period = exp.dt
    if cfg.sync.enabled:
        ds.sync_cob_id = cfg.sync.cob_id
    return ds


def measurement_model(exp) -> dict:
    """The quantisation the configured backends apply (Device.measurement_model), joined."""
    cfg = exp.device
    drive = backend_class(cfg.drive, "drive", "device.drive").measurement_model(exp)
    sensor = backend_class(cfg.sway_sensor, "sway_sensor", "device.sway_sensor").measurement_model(exp)
    return {"crank_angle": drive["crank_angle"], "current": drive["current"], "sway_angle": sensor["sway_angle"]}


class DeviceSet:
    """The rig as the loop sees it: backends on one bus, one Reading, one command path."""

    def __init__(self, bus: can.BusABC, drive: Device, sway_sensor: Device, port: Port | None = None,
                 max_frames: int = 200):
        self.bus = bus
        self.port = port or Port(bus)
        self.drive, self.sway_sensor = drive, sway_sensor
        self.devices = [drive] if sway_sensor is drive else [drive, sway_sensor]
        self._roles = {id(drive): frozenset({"drive"} | ({"sway_sensor"} if sway_sensor is drive else set())),
                       id(sway_sensor): frozenset({"sway_sensor"} | ({"drive"} if sway_sensor is drive else set()))}
        self._route: dict[int, Device] = {}
        for d in self.devices:
            for i in d.rx_ids:
                other = self._route.get(i)
                if other is not None and other is not d:
                    raise DeviceError(f"CAN id 0x{i & 0x1FFFFFFF:x} is claimed by both {type(other).__name__} "
                                      f"and {type(d).__name__}: give them different identifiers")
                self._route[i] = d
        self._rx = ReceiveErrors(bus)
        self.max_frames = max_frames
        self.frames_ignored = 0            # frames with identifiers no backend owns
        self.reading = Reading()
        self.sync_cob_id: int | None = None   # set by open_devices from [device.sync]
        self.error_frames = 0
        self.bus_fault: str | None = None     # bus-off or error-passive seen in an error frame
        self._reads = 0
        self._bus_state_alarm: str | None = None
        self._last_keepalive = -math.inf
        self.period = 0.001                   # the control period [s] (open_devices sets it)

    # -- receive ------------------------------------------------------------------
    def recv(self, timeout: float) -> can.Message | None:
        return self._rx.recv(timeout)

    def handle(self, msg: can.Message, now: float) -> None:
        if msg.is_error_frame:
            self._on_error_frame(msg)
            return
        key = msg.arbitration_id | (EXTENDED if msg.is_extended_id else 0)
        dev = self._route.get(key)
        if dev is None and msg.is_extended_id:
            dev = self._route.get(msg.arbitration_id)    # an 11-bit id sent as extended: the backend rejects it
        if dev is None:
            self.frames_ignored += 1
            return
        dev.handle(msg, now)

    def _on_error_frame(self, msg: can.Message) -> None:
        """SocketCAN's error frame classes (linux/can/error.h): count all; bus-off and error-passive
        are the bus failing, and stop the run."""
        self.error_frames += 1
        cls, d = msg.arbitration_id, bytes(msg.data) + bytes(8)
        if cls & CAN_ERR_BUSOFF:
            self.bus_fault = self.bus_fault or f"CAN bus-off (error frame class 0x{cls:X})"
        elif cls & CAN_ERR_CRTL and d[1] & (CAN_ERR_CRTL_RX_PASSIVE | CAN_ERR_CRTL_TX_PASSIVE):
            side = "tx" if d[1] & CAN_ERR_CRTL_TX_PASSIVE else "rx"
            self.bus_fault = self.bus_fault or f"CAN controller error-passive ({side}; error frame 0x{cls:X}, 0x{d[1]:02X})"

    def _bus_alarm(self) -> str | None:
        if self.bus_fault:
            return self.bus_fault
        state = getattr(self.bus, "state", None)      # interfaces that report it (pcan, kvaser, ...)
        if state in (can.BusState.ERROR, can.BusState.PASSIVE):
            return f"CAN bus state {state.name} reported by the interface"
        hidden = self._unseen_peers()
        if hidden:
            return hidden
        if self.port.send_errors:
            return (f"CAN send failed {self.port.send_errors} time(s) (last: {self.port.last_send_error}): "
                    "a drive command may not have gone out")
        return None

    def _unseen_peers(self, grace_s: float | None = None) -> str | None:
        """On a point-to-point bus (crane_local), nodes on the bus that have not connected to this
        one: they could command the rig unheard (CAN itself broadcasts every frame to every node)."""
        unseen = getattr(self.bus, "unseen_peers", None)
        if not callable(unseen):
            return None
        who = unseen() if grace_s is None else unseen(grace_s)
        return f"a node on the bus is not connected to this controller: {who}" if who else None

    def poll(self, now: float, timeout: float = 0.0) -> int:
        """Handle what has arrived (waiting up to `timeout` for the first frame), at most max_frames."""
        n = 0
        while n < self.max_frames:
            msg = self._rx.recv(timeout if n == 0 else 0.0)
            if msg is None:
                break
            self.handle(msg, now)
            n += 1
        return n

    def read(self, now: float) -> Reading:
        r = self.reading
        for d in self.devices:
            d.update(r, self._roles[id(d)], now)
        if self._reads % 64 == 0 or self.bus_fault or self.port.send_errors:   # bus state: ~16 Hz at 1 kHz
            self._bus_state_alarm = self._bus_alarm()
        self._reads += 1
        if self._bus_state_alarm:
            r.alarm = r.alarm or self._bus_state_alarm
        return r

    # -- command ------------------------------------------------------------------
    def command(self, cmd: DriveCommand, cycle: int = -1) -> int | None:
        """The drive command, then SYNC where configured (it applies the command and starts sampling)."""
        token = self.drive.command(cmd, cycle)
        if self.sync_cob_id is not None:
            self.port.send(self.sync_cob_id, b"")
            now = time.monotonic()
            for d in self.devices:
                d.on_sync()
            r = self.reading
            for smp, dev in ((r.crank_angle, self.drive), (r.sway_angle, self.sway_sensor)):
                if dev.sampled_on_sync:
                    smp.sync_driven = True
                    smp.pending.append(now)
        return token

    def keepalive(self, now: float) -> None:
        """Outside the cycle (waiting for first samples): with SYNC, a disabled command and SYNC every
        10 ms, so nodes that sample only on SYNC can be heard."""
        if self.sync_cob_id is not None and now - self._last_keepalive >= 0.01:
            self._last_keepalive = now
            self.command(DISABLE)

    def frame_counts(self) -> tuple[int, int]:
        """(frames rejected, frames lost) over all backends."""
        rej = lost = 0
        for d in self.devices:
            st = d.stats()
            rej += sum(st.get("frames_rejected", {}).values())
            lost += st.get("frames_lost", 0)
        return rej, lost

    def start(self, deadline: float, listen_s: float = MASTER_LISTEN_S) -> None:
        """Listen first (`listen_s`, sending nothing): another master's SYNC or drive commands on the
        bus mean a run is live, and start-up (NMT, SDO, a disabled command) would take it over.
        Then each backend's start-up."""
        other = self.another_master(listen_s)
        if other:
            raise DeviceError(f"another master is running this rig: {other} on the bus; stop it first "
                              "(starting here would take its drive over)")
        # the nodes already on the bus have connected to this one by now (a later joiner connects
        # at once): wait a little for a slow one, then refuse to start while one is hidden
        end = time.monotonic() + HIDDEN_WAIT_S
        while (hidden := self._unseen_peers(0.0)) and time.monotonic() < end:
            self.recv(0.02)
        if hidden:
            raise DeviceError(f"{hidden}; frames it sends to the rig would go unseen: stop it, or have it join the "
                              "bus as every node does (drivers/localbus.py)")
        for d in self.devices:
            d.start(deadline)

    def another_master(self, window_s: float) -> str | None:
        """The frames only a master sends (devices' master_ids, the SYNC COB-ID) heard within `window_s`."""
        ids = set().union(*(d.master_ids for d in self.devices))
        if self.sync_cob_id is not None:
            ids.add(self.sync_cob_id)
        seen: dict[int, int] = {}
        end = time.monotonic() + window_s
        while (left := end - time.monotonic()) > 0:
            msg = self.recv(left)
            if msg is not None and not msg.is_error_frame and msg.arbitration_id in ids and not msg.is_extended_id:
                seen[msg.arbitration_id] = seen.get(msg.arbitration_id, 0) + 1
        return ", ".join(f"0x{i:03X} x{n} in {window_s:g} s" for i, n in sorted(seen.items())) or None

    def forget_sequences(self) -> None:
        for d in self.devices:
            d.forget_sequences()

    def stop(self) -> None:
        """Quick stop, held until the drive reports its ramp has ended (at most drive.stop_wait_s(): the
        quick stop is repeated every control period, with SYNC, so the drive keeps answering and its
        watchdog keeps being fed), then disable voltage (never while the ramp runs, unless the bound
        expires), then each backend's own shutdown. Never raises: the bus may be gone."""
        try:
            self.command(QUICK_STOP)
            wait = self.drive.stop_wait_s()
            end = time.monotonic() + wait
            period = max(0.001, self.period)
            while time.monotonic() < end:
                self.poll(time.monotonic(), min(period, max(0.0, end - time.monotonic())))
                self.read(time.monotonic())
                if self.drive.stopped():
                    break
                self.command(QUICK_STOP)
        except Exception:
            pass
        try:
            self.command(DISABLE)
        except Exception:
            pass
        for d in self.devices:
            try:
                d.stop()
            except Exception:          # the other backends still get their stop
                pass

    @property
    def recv_errors(self) -> int:
        return self._rx.count

    @property
    def last_recv_error(self) -> str | None:
        return self._rx.last

    def stats(self) -> dict:
        out = {"frames_ignored": self.frames_ignored, "recv_errors": self.recv_errors,
               "last_recv_error": self.last_recv_error, "send_errors": self.port.send_errors,
               "last_send_error": self.port.last_send_error, "error_frames": self.error_frames,
               "bus_fault": self.bus_fault}
        for d in self.devices:
            out[d.name] = d.stats()
        return out
