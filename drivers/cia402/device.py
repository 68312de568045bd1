"""A CiA 402 servo drive on CANopen as the loop's drive (and crank-angle) backend.

Start-up (`start`, before the loop, through the `canopen` package: its object dictionary from the
EDS, its SDO client and PDO maps), each write read back, any SDO abort named with its step:
1. NMT pre-operational; device type 0x1000 must be CiA 402 (a node that does not answer: the
   node ids heard on the bus are named).
2. The plan from the EDS (`plan`): every object this backend needs, all missing ones named at once.
3. Motor rated current 0x6075 must match [device.cia402] rated_current; motor rated torque 0x6076
   must match torque_constant * 0x6075 within torque_constant_tolerance (target torque 0x6071 and
   max torque 0x6072 are per mille of 0x6076, CiA 402).
4. The DCF's ParameterValue entries, then [device.cia402] startup_sdo, downloaded.
5. Quick stop option code 0x605A; modes of operation 0x6060 (from 0x6502, or tried and checked in
   0x6061 where the drive has no 0x6502); max torque 0x6072.
6. RPDO1 = controlword + target torque, TPDO1 = statusword + position actual + current actual,
   synchronous (transmission type 1); a read-only mapping is kept if it carries what is needed.
   The mapping is read back and decoding follows the mapping in force.
7. SYNC COB-ID 0x1005, the drive's heartbeat 0x1017, and the drive-side watchdog: the drive consumes
   this controller's heartbeat (0x1016) and reacts per 0x6007 when it stops (the controller died).
8. NMT operational, and the drive's heartbeat must say so.

In the loop (a fast path, no canopen objects): command() sends RPDO1 (and the controller's
heartbeat when due); the SYNC that DeviceSet sends next applies it and makes the drive answer with
TPDO1. The CiA 402 state machine is walked one transition per command (shutdown -> switch on ->
enable operation); the torque target is non-zero only in OPERATION ENABLED. The stop (DeviceSet.stop)
is a quick stop, held until the statusword shows the ramp has ended (bounded by stop_timeout_s),
then disable voltage, by RPDO and by SDO. EMCY frames name the fault in the stop reason; a heartbeat
that stops or leaves OPERATIONAL raises an alarm.
"""
from __future__ import annotations

import math
import queue
import struct
import time
from pathlib import Path

import can

from drivers.cia402 import profile as p402
from drivers.cia402.profile import Cw, Mode, State
from drivers.device import Device, DeviceError, DriveCommand, DriveState, Port, Reading, Sample

DEFAULT_EDS = Path(__file__).with_name("crane_drive.eds")
_RPDO = struct.Struct("<Hh")        # controlword, target torque [per mille]: the mapping this backend writes
_TPDO = struct.Struct("<Hih")       # statusword, position actual [inc], current actual [per mille]: the same
RPDO_MAP = ((p402.CONTROLWORD, 0, 16), (p402.TARGET_TORQUE, 0, 16))
TPDO_MAP = ((p402.STATUSWORD_IDX, 0, 16), (p402.POSITION_ACTUAL, 0, 32), (p402.CURRENT_ACTUAL, 0, 16))
_INT = {0x0002: "b", 0x0003: "h", 0x0004: "i", 0x0005: "B", 0x0006: "H", 0x0007: "I"}
NMT_ID = 0x000                      # NMT commands: the master's alone
NMT_OPERATIONAL, NMT_PRE_OPERATIONAL, NMT_BOOTUP = 0x05, 0x7F, 0x00
NMT_STATE_NAMES = {0x00: "BOOT-UP", 0x04: "STOPPED", 0x05: "OPERATIONAL", 0x7F: "PRE-OPERATIONAL"}

_DRIVE_STATE = {State.NOT_READY: DriveState.DISABLED, State.SWITCH_ON_DISABLED: DriveState.DISABLED,
                State.READY: DriveState.DISABLED, State.SWITCHED_ON: DriveState.DISABLED,
                State.OPERATION_ENABLED: DriveState.ENABLED, State.QUICK_STOP_ACTIVE: DriveState.STOPPING,
                State.FAULT_REACTION: DriveState.FAULT, State.FAULT: DriveState.FAULT}


class _Pump:
    """Start-up only: hands received frames to canopen's Network (SDO answers, heartbeats) from a
    thread while the SDO client waits; the loop later reads the bus itself."""

    def __init__(self, bus, net):
        import threading
        self.bus, self.net, self._stop = bus, net, threading.Event()
        self.errors = 0
        self.node_ids: set[int] = set()      # nodes heard by heartbeat or boot-up
        self.thread = threading.Thread(target=self._run, name="canopen-startup", daemon=True)
        self.thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                msg = self.bus.recv(0.01)
            except (can.CanError, OSError, ValueError):
                self.errors += 1
                continue
            if msg is not None and not msg.is_error_frame:
                cid = msg.arbitration_id
                if (0x700 < cid < 0x780 and len(msg.data) == 1) or (0x580 < cid < 0x600 and len(msg.data) == 8):
                    self.node_ids.add(cid & 0x7F)              # heartbeats, boot-ups, SDO answers
                self.net.notify(msg.arbitration_id, msg.data, msg.timestamp)

    def stop(self) -> None:
        self._stop.set()
        self.thread.join(1.0)


def eds_path(cfg) -> Path:
    return Path(cfg.eds) if cfg.eds else DEFAULT_EDS


def _var(od, index: int, sub: int = 0):
    obj = od[index]
    return obj[sub] if hasattr(obj, "subindices") else obj


def plan(od, c) -> list[str]:
    """What start-up will do with a drive of object dictionary `od` (canopen, from its EDS), as lines;
    DeviceError naming every object it lacks that this backend needs (so a real drive's EDS can be
    checked before the drive is on the bus)."""
    missing = []
    need = {p402.DEVICE_TYPE: "device type", p402.CONTROLWORD: "controlword", p402.STATUSWORD_IDX: "statusword",
            p402.MODES_OF_OPERATION: "modes of operation", p402.POSITION_ACTUAL: "position actual value",
            p402.TARGET_TORQUE: "target torque", p402.MOTOR_RATED_CURRENT: "motor rated current (torque scaling)",
            p402.MOTOR_RATED_TORQUE: "motor rated torque (the unit of target torque)",
            p402.RPDO1_COMM: "RPDO1 communication", p402.RPDO1_MAP: "RPDO1 mapping",
            p402.TPDO1_COMM: "TPDO1 communication", p402.TPDO1_MAP: "TPDO1 mapping"}
    if not c.drive_has_own_watchdog:
        need[p402.CONSUMER_HEARTBEAT] = ("consumer heartbeat time: without it nothing stops the drive when this "
                                         "controller dies (set drive_has_own_watchdog only if the drive has another)")
    for idx, what in need.items():
        if idx not in od:
            missing.append(f"0x{idx:04X} ({what})")
    for idx, what in ((p402.CONTROLWORD, "controlword"), (p402.TARGET_TORQUE, "target torque")):
        if idx in od and not _var(od, idx).pdo_mappable:
            missing.append(f"0x{idx:04X} ({what}) mappable to an RPDO")
    current = next((i for i in (p402.CURRENT_ACTUAL, p402.TORQUE_ACTUAL) if i in od), None)
    lines = []
    if p402.SUPPORTED_MODES in od:
        sup = _var(od, p402.SUPPORTED_MODES).default or 0
        want = {"cst": (Mode.CYCLIC_SYNC_TORQUE,), "profile_torque": (Mode.PROFILE_TORQUE,),
                "auto": (Mode.CYCLIC_SYNC_TORQUE, Mode.PROFILE_TORQUE)}[c.mode]
        if sup and not any(sup & m.supported_bit for m in want):
            missing.append(f"a torque mode in supported drive modes 0x6502 (EDS default 0x{sup:08X}: no "
                           f"{' or '.join(m.name.lower() for m in want)})")
        lines.append(f"mode: {c.mode} from supported drive modes 0x6502")
    else:
        lines.append(f"mode: {c.mode}, tried and checked in 0x6061 (no 0x6502: the supported modes are unknown)")
    if missing:
        raise DeviceError(f"{c.node_name}: the EDS lacks " + "; ".join(missing))
    lines += [f"scale: target torque per mille of 0x6076, checked against K_t {c.torque_constant} N m/A x 0x6075",
              "RPDO1: 0x6040 controlword, 0x6071 target torque (synchronous)",
              "TPDO1: 0x6041 statusword, 0x6064 position actual" +
              (f", 0x{current:04X} {'current' if current == p402.CURRENT_ACTUAL else 'torque'} actual" if current else
               " (no current or torque actual: measured current not available)"),
              f"watchdog: consumer heartbeat 0x1016 = node {c.master_node_id} every {c.consumer_heartbeat_ms} ms"
              + (f", 0x6007 = {c.abort_connection_option} ({p402.ABORT_CONNECTION_OPTIONS[c.abort_connection_option]})"
                 if p402.ABORT_CONNECTION in od else ", no 0x6007 (the drive's own reaction)")
              if p402.CONSUMER_HEARTBEAT in od else "watchdog: the drive's own (drive_has_own_watchdog = true)",
              f"stop: quick stop option code 0x605A = {c.quick_stop_option_code}" if p402.QUICK_STOP_OPTION in od
              else "stop: no 0x605A: the drive's own quick stop reaction"]
    return lines


class PdoLayout:
    """Where the objects this backend reads or writes sit in a PDO, from the mapping in force."""

    def __init__(self, od, entries):
        self.entries = tuple(entries)                   # (index, sub, bits)
        fmt, self.size = "<", 0
        for idx, sub, bits in self.entries:
            if bits % 8:
                raise DeviceError(f"PDO entry 0x{idx:04X}:{sub} of {bits} bits is not byte-aligned")
            try:
                ch = _INT.get(_var(od, idx, sub).data_type) if idx in od else None
            except KeyError:
                ch = None
            fmt += ch if ch and struct.calcsize(ch) * 8 == bits else f"{bits // 8}s"
            self.size += bits // 8
        self.struct = struct.Struct(fmt)
        self.position = {idx: k for k, (idx, _, _) in enumerate(self.entries)}

    def __contains__(self, index: int) -> bool:
        return index in self.position


class Cia402Drive(Device):
    name = "cia402"

    def __init__(self, exp, port: Port, lockstep: bool = False):
        c = exp.device.cia402
        self.c, self.port, self.exp, self.lockstep = c, port, exp, lockstep
        n = c.node_id
        self.tpdo_id, self.rpdo_id, self.hb_id, self.emcy_id = 0x180 + n, 0x200 + n, 0x700 + n, 0x80 + n
        self.sdo_rx_id = 0x580 + n
        # what only this master sends: NMT, SDO requests to its drive, SYNC. From anyone else, an alarm
        self.sync_id = exp.device.sync.cob_id if exp.device.sync.enabled else None
        self.rx_ids = frozenset({self.tpdo_id, self.hb_id, self.emcy_id, self.sdo_rx_id, 0x600 + n, self.rpdo_id, NMT_ID}
                                | ({self.sync_id} if self.sync_id is not None else set()))
        self.master_ids = frozenset({self.rpdo_id, 0x600 + n, NMT_ID})
        self.rad_per_inc = 2.0 * math.pi / c.counts_per_crank_rev
        self._crank = Sample(period=exp.dt)          # one TPDO per SYNC, one SYNC per control period
        self.statusword: int | None = None
        self.current_actual = math.nan
        self.mode: Mode | None = None
        self.emcy: str | None = None                  # the latest EMCY with a non-zero code
        self.emcy_frames = 0
        self.nmt_state: int | None = None
        self.t_heartbeat = -math.inf
        self.heartbeats = 0
        self.bootups = 0
        self.rejected = {"wrong_length": 0, "wrong_format": 0}
        self.foreign_rpdos = 0                        # RPDO1 frames this node did not send: a second master
        self.sdo_in_loop = 0                          # SDO frames during the run (nobody should be talking SDO)
        self.foreign_frames = 0                       # NMT, SDO requests to the drive, SYNC sent by another node
        self.foreign_first: str | None = None         # the first of them, as an alarm text
        self._syncs = 0                               # SYNCs sent (the token of the command they apply)
        self._answered: int | None = None
        self._answered_t = math.nan
        self._last_cw = 0
        self._started = False
        # the scaling and the layouts as configured, until start() reads the drive's own
        self.rated_torque = c.rated_torque            # [N m], 0x6076
        self.limit_permille = 0
        self._tpdo = _TPDO
        self._tpdo_at = (0, 1, 2)                     # statusword, position, current (or None)
        self._tpdo_current = p402.CURRENT_ACTUAL
        self._rpdo_pack = _RPDO.pack
        self.mapping: dict[str, list[str]] = {}
        self.startup: list[str] = []                  # what start-up wrote, read back
        self.master_hb_id = 0x700 + c.master_node_id
        self._hb_period = c.master_heartbeat_ms / 1000.0
        self._next_master_hb = -math.inf
        self.master_heartbeats = 0
        self.watchdog = "none"

    # -- start-up (blocking, before the loop) ------------------------------------
    def start(self, deadline: float) -> None:
        import canopen
        c, name = self.c, self.c.node_name
        eds = eds_path(c)
        if not eds.is_file():
            raise DeviceError(f"device.cia402.eds: {str(eds)!r}: no such file")
        try:
            od = canopen.import_od(str(eds), c.node_id)
        except Exception as exc:
            raise DeviceError(f"device.cia402.eds: {str(eds)!r} is not a readable EDS ({exc})") from None
        self.startup = plan(od, c)
        net = canopen.Network(self.port.bus)
        node = canopen.RemoteNode(c.node_id, od)
        net.add_node(node)
        node.sdo.RESPONSE_TIMEOUT = c.sdo_timeout_s
        node.sdo.MAX_RETRIES = 1
        hb: list[int] = []
        net.subscribe(self.hb_id, lambda cid, data, ts: hb.append(data[0] if data else -1))
        pump = _Pump(self.port.bus, net)
        step = "NMT pre-operational"
        try:
            step = "reading device type 0x1000"
            dtype = self._first_contact(node, pump, deadline)
            if dtype & 0xFFFF != 402:
                raise DeviceError(f"{name}: device type 0x{dtype:08X} is not CiA 402 (low word {dtype & 0xFFFF})")
            step = "reading motor rated current 0x6075 and rated torque 0x6076"
            self._check_scaling(node)
            step = "downloading the DCF and startup_sdo"
            self._download(node)
            if p402.QUICK_STOP_OPTION in od:
                step = "writing quick stop option code 0x605A"
                self._write(node, p402.QUICK_STOP_OPTION, 0, c.quick_stop_option_code)
            step = "choosing the mode of operation 0x6060"
            self.mode = self._set_mode(node, od)
            limit = self.exp.controller.current_limit
            self.limit_permille = p402.torque_permille(limit, c.torque_constant, self.rated_torque)
            if not 0 < self.limit_permille <= 32767:
                raise DeviceError(f"controller.current_limit = {limit} A is {self.limit_permille} per mille of the "
                                  f"rated torque {self.rated_torque} N m: outside the int16 target torque")
            if p402.MAX_TORQUE in od:
                step = "writing max torque 0x6072"
                self._write(node, p402.MAX_TORQUE, 0, self.limit_permille)
            step = "writing the PDO mapping (0x1400/0x1600, 0x1800/0x1A00)"
            self._map_pdos(node, od)
            step = "writing COB-ID SYNC 0x1005"
            if p402.SYNC_COB_ID in od:
                self._write(node, p402.SYNC_COB_ID, 0, self.exp.device.sync.cob_id)
            step = "writing producer heartbeat time 0x1017"
            self._write(node, p402.HEARTBEAT_TIME, 0, c.heartbeat_ms)
            step = "configuring the drive-side watchdog (0x1016, 0x6007)"
            self._watchdog(node, od)
            step = "NMT start (operational)"
            hb.clear()
            node.nmt.send_command(0x01)
            end = min(deadline, time.monotonic() + max(1.0, 3 * c.heartbeat_timeout_ms / 1000))
            while NMT_OPERATIONAL not in hb:
                if time.monotonic() > end:
                    seen = ", ".join(NMT_STATE_NAMES.get(s, str(s)) for s in hb[-3:]) or "no heartbeat at all"
                    raise DeviceError(f"{name}: not OPERATIONAL after NMT start (heartbeat: {seen})")
                time.sleep(0.005)
        except DeviceError:
            raise
        except canopen.SdoAbortedError as exc:
            raise DeviceError(f"{name}: {step}: SDO abort {exc}") from None
        except canopen.SdoCommunicationError as exc:
            raise DeviceError(f"{name}: {step}: no SDO answer ({exc})") from None
        except (can.CanError, OSError) as exc:
            raise DeviceError(f"{name}: {step}: bus error {exc}") from None
        finally:
            pump.stop()
        self.nmt_state, self.t_heartbeat = NMT_OPERATIONAL, time.monotonic()
        self._started = True

    def _first_contact(self, node, pump, deadline: float) -> int:
        """Device type 0x1000, asked again and again (the drive may still be booting). After 1 s the
        other node ids are asked too (an SDO upload of 0x1000 to each):
        if others answer, the node id is wrong, said at once; if none does, keep trying until `deadline`
        (safety.first_contact_timeout_s: a rig or drive may still be starting)."""
        import canopen
        t0 = time.monotonic()
        # short first tries, so a wrong node id is told in ~2 s; longer ones after, for a slow drive or host
        node.sdo.RESPONSE_TIMEOUT = min(0.3, self.c.sdo_timeout_s)   # (MAX_RETRIES stays 1: 0 retries for ever)
        next_scan, scanned = t0 + 1.0, False
        asked = 0
        try:
            while True:
                node.nmt.send_command(0x80)              # enter pre-operational (SDO and PDO set-up allowed)
                try:
                    asked += 1
                    dtype = self._sdo_int(node, p402.DEVICE_TYPE)
                    self._drain_late_answers(node, asked - 1)
                    return dtype
                except canopen.SdoCommunicationError:
                    node.sdo.RESPONSE_TIMEOUT = min(2 * node.sdo.RESPONSE_TIMEOUT, max(2.0, self.c.sdo_timeout_s))
                now = time.monotonic()
                if now >= next_scan:                     # who else is there (every 2 s while nobody answers)
                    next_scan, scanned = now + 2.0, True
                    self._scan()
                    time.sleep(0.2)
                others = sorted(i for i in pump.node_ids if i != self.c.node_id)
                if (others and scanned) or now > deadline:
                    break
        finally:
            node.sdo.RESPONSE_TIMEOUT = self.c.sdo_timeout_s
        raise DeviceError(f"{self.c.node_name}: no SDO answer within {time.monotonic() - t0:.1f} s; "
                          + (f"node ids heard on the bus: {', '.join(map(str, others))} (is device.cia402.node_id = "
                             f"{self.c.node_id} right?)" if others else "no CANopen node answered at all (powered? "
                             "on this bus? same bitrate?)"))

    @staticmethod
    def _drain_late_answers(node, outstanding: int) -> None:
        """After `outstanding` requests that timed out, that many answers may still come: a drive
        (or a rig) that was not serving yet answers every request queued for it at once, and the
        next transfer would take one of them for its own ("Node returned a value for 0x1000"). Read
        them away until they have all come, or none has for a while."""
        quiet = max(1.0, 2 * node.sdo.RESPONSE_TIMEOUT)
        end = time.monotonic() + quiet
        while outstanding > 0:
            left = end - time.monotonic()
            if left <= 0:
                break
            try:
                node.sdo.responses.get(timeout=left)
            except queue.Empty:
                break
            outstanding -= 1
            end = time.monotonic() + quiet
        node.sdo.responses = queue.Queue()

    def _scan(self) -> None:
        """An SDO upload of 0x1000 to every node id but ours (as canopen's scanner does; ours would
        answer into our next transfer), paced, and not through the Port: a full transmit queue here
        is no failed drive command (Port.send_errors stop the run)."""
        for i in range(1, 128):
            if i == self.c.node_id:
                continue
            try:
                self.port.bus.send(can.Message(arbitration_id=0x600 + i, data=b"\x40\x00\x10\x00\x00\x00\x00\x00",
                                               is_extended_id=False), timeout=0.01)
            except (can.CanError, OSError, ValueError):
                pass
            time.sleep(0.0005)

    @staticmethod
    def _sdo_int(node, index: int, sub: int = 0) -> int:
        var = node.sdo[index] if sub == 0 else node.sdo[index][sub]
        return int(var.raw)

    def _write(self, node, index: int, sub: int, value: int) -> None:
        """An SDO download, read back: a drive that takes a value and keeps another is named."""
        obj = node.sdo[index]
        var = obj[sub] if hasattr(obj.od, "subindices") else obj
        var.raw = value
        if var.od.readable:
            back = var.raw
            if back != value:
                raise DeviceError(f"{self.c.node_name}: wrote {value} to 0x{index:04X}:{sub}, read back {back}")
        self.startup.append(f"0x{index:04X}:{sub} = {value}")

    def _check_scaling(self, node) -> None:
        c = self.c
        rated_ma = self._sdo_int(node, p402.MOTOR_RATED_CURRENT)
        if abs(rated_ma - c.rated_current * 1000) > 0.5:
            raise DeviceError(f"device.cia402.rated_current = {c.rated_current} A, but the drive's motor rated "
                              f"current (0x6075) is {rated_ma} mA: target torque would be scaled wrongly")
        rated_mnm = self._sdo_int(node, p402.MOTOR_RATED_TORQUE)
        drive_kt = rated_mnm / rated_ma if rated_ma else math.nan
        if not rated_mnm or not abs(drive_kt - c.torque_constant) <= c.torque_constant_tolerance * c.torque_constant:
            raise DeviceError(f"{c.node_name}: motor rated torque 0x6076 = {rated_mnm} mN m and rated current 0x6075 = "
                              f"{rated_ma} mA give K_t {drive_kt:.4g} N m/A, but device.cia402.torque_constant = "
                              f"{c.torque_constant} N m/A (tolerance {c.torque_constant_tolerance:.0%}): every torque "
                              "command would be off by their ratio; correct the drive's motor data or the TOML")
        self.rated_torque = rated_mnm / 1000.0

    def _download(self, node) -> None:
        """The DCF's ParameterValue entries (as canopen's load_configuration takes them), then startup_sdo."""
        import canopen
        c = self.c
        if c.dcf:
            if not Path(c.dcf).is_file():
                raise DeviceError(f"device.cia402.dcf: {c.dcf!r}: no such file")
            try:
                dcf = canopen.import_od(c.dcf, c.node_id)
            except Exception as exc:
                raise DeviceError(f"device.cia402.dcf: {c.dcf!r} is not a readable DCF ({exc})") from None
            for obj in dcf.values():
                for var in (obj.values() if hasattr(obj, "subindices") else (obj,)):
                    if var.value is not None and var.writable:
                        self._named_write(node, var.index, var.subindex, int(var.value), "DCF")
        for index, sub, value in c.startup_sdo:
            self._named_write(node, index, sub, value, "startup_sdo")

    def _named_write(self, node, index: int, sub: int, value: int, source: str) -> None:
        import canopen
        try:
            self._write(node, index, sub, value)
        except (KeyError, canopen.SdoAbortedError) as exc:
            what = "not in the EDS" if isinstance(exc, KeyError) else f"SDO abort {exc}"
            raise DeviceError(f"{self.c.node_name}: {source} write 0x{index:04X}:{sub} = {value}: {what}") from None

    def _set_mode(self, node, od) -> Mode:
        """From supported drive modes 0x6502 where the drive has it; else the configured mode is tried
        (auto: cyclic synchronous torque, then profile torque) and checked in 0x6061."""
        import canopen
        want, name = self.c.mode, self.c.node_name
        cst, pt = Mode.CYCLIC_SYNC_TORQUE, Mode.PROFILE_TORQUE
        order = {"cst": [cst], "profile_torque": [pt], "auto": [cst, pt]}[want]
        if p402.SUPPORTED_MODES in od:
            supported = self._sdo_int(node, p402.SUPPORTED_MODES)
            order = [m for m in order if supported & m.supported_bit]
            if not order:
                has = "neither cyclic synchronous torque nor profile torque" if want == "auto" else f"no {want}"
                raise DeviceError(f"{name}: device.cia402.mode = {want!r}, but supported drive modes 0x6502 = "
                                  f"0x{supported:08X} has {has}")
        tried = []
        for m in order:
            try:
                node.sdo[p402.MODES_OF_OPERATION].raw = int(m)
            except canopen.SdoAbortedError as exc:
                tried.append(f"{m.name}: SDO abort {exc}")
                continue
            shown = self._sdo_int(node, p402.MODES_DISPLAY) if p402.MODES_DISPLAY in od else int(m)
            if shown == int(m):
                self.startup.append(f"0x6060 = {int(m)} ({m.name}), 0x6061 shows it")
                return m
            tried.append(f"{m.name}: 0x6061 shows {shown}")
        raise DeviceError(f"{name}: no torque mode could be set ({'; '.join(tried)})")

    def _map_pdos(self, node, od) -> None:
        """Write RPDO1/TPDO1, keep a read-only mapping if it carries the objects, then read back
        what is in force and decode by it."""
        import canopen
        r, t = node.rpdo[1], node.tpdo[1]            # written whole below, then read back from the drive
        current = p402.CURRENT_ACTUAL if p402.CURRENT_ACTUAL in od else p402.TORQUE_ACTUAL if p402.TORQUE_ACTUAL in od \
            else None
        for pdo, cob, objs in ((r, self.rpdo_id, (p402.CONTROLWORD, p402.TARGET_TORQUE)),
                               (t, self.tpdo_id, (p402.STATUSWORD_IDX, p402.POSITION_ACTUAL) + ((current,) if current else ()))):
            pdo.clear()
            for idx in objs:
                pdo.add_variable(idx)
            pdo.cob_id, pdo.trans_type, pdo.enabled = cob, 1, True
            try:
                pdo.save()
            except canopen.SdoAbortedError as exc:
                if exc.code != 0x06010002:                     # read-only: a fixed mapping, checked below
                    raise
                pdo.com_record[1].raw = cob                    # save() left it invalid: make it valid again
                self.startup.append(f"{pdo.name}: fixed mapping (SDO abort 0x06010002), used as the drive has it")
        node.rpdo.read()                                       # what is in force now
        node.tpdo.read()
        self._use_mapping(od, r, t)

    def _use_mapping(self, od, r, t) -> None:
        name = self.c.node_name
        entries = {pdo: [(v.index, v.subindex, v.length) for v in pdo.map] for pdo in (r, t)}
        self.mapping = {pdo.name: [f"0x{i:04X}:{s}/{b}" for i, s, b in entries[pdo]] for pdo in (r, t)}
        for pdo, cob in ((r, self.rpdo_id), (t, self.tpdo_id)):
            if not pdo.enabled or pdo.cob_id != cob:
                raise DeviceError(f"{name}: {pdo.name} is {'disabled' if not pdo.enabled else f'on 0x{pdo.cob_id:03X}'} "
                                  f"after configuration (needed: enabled on 0x{cob:03X})")
            if pdo.trans_type is not None and not 1 <= pdo.trans_type <= 240:
                raise DeviceError(f"{name}: {pdo.name} transmission type {pdo.trans_type}: needed synchronous (1), "
                                  "every SYNC")
        rl, tl = PdoLayout(od, entries[r]), PdoLayout(od, entries[t])
        lack = [f"{pdo} lacks 0x{i:04X} ({what})" for pdo, lay, i, what in (
            ("RPDO1", rl, p402.CONTROLWORD, "controlword"), ("RPDO1", rl, p402.TARGET_TORQUE, "target torque"),
            ("TPDO1", tl, p402.STATUSWORD_IDX, "statusword"), ("TPDO1", tl, p402.POSITION_ACTUAL, "position actual"))
            if i not in lay]
        extra = [f"0x{i:04X}" for i, _, _ in rl.entries if i not in (p402.CONTROLWORD, p402.TARGET_TORQUE)]
        if extra:
            lack.append(f"RPDO1 also maps {', '.join(extra)}, which this controller does not command")
        if lack:
            raise DeviceError(f"{name}: the PDO mapping in force does not fit: {'; '.join(lack)} "
                              f"(RPDO1 {self.mapping[r.name]}, TPDO1 {self.mapping[t.name]})")
        cw_at, tq_at = rl.position[p402.CONTROLWORD], rl.position[p402.TARGET_TORQUE]
        st = rl.struct

        def pack(cw: int, torque: int) -> bytes:
            v = [0, 0]
            v[cw_at], v[tq_at] = cw, torque
            return st.pack(*v)
        self._rpdo_pack = pack
        cur = tl.position.get(p402.CURRENT_ACTUAL, tl.position.get(p402.TORQUE_ACTUAL))
        self._tpdo_current = p402.CURRENT_ACTUAL if p402.CURRENT_ACTUAL in tl else p402.TORQUE_ACTUAL
        self._tpdo, self._tpdo_at = tl.struct, (tl.position[p402.STATUSWORD_IDX], tl.position[p402.POSITION_ACTUAL], cur)

    def _watchdog(self, node, od) -> None:
        c = self.c
        if p402.CONSUMER_HEARTBEAT not in od:
            self.watchdog = "the drive's own (drive_has_own_watchdog)"
            return                                              # plan() refused this unless the TOML says so
        value = c.master_node_id << 16 | c.consumer_heartbeat_ms
        self._write(node, p402.CONSUMER_HEARTBEAT, 1, value)
        self.watchdog = f"consumer heartbeat: node {c.master_node_id}, {c.consumer_heartbeat_ms} ms"
        if p402.ABORT_CONNECTION in od:
            self._write(node, p402.ABORT_CONNECTION, 0, c.abort_connection_option)
            self.watchdog += f", 0x6007 = {c.abort_connection_option}"

    # -- receive -----------------------------------------------------------------
    def handle(self, msg: can.Message, now: float) -> None:
        cid = msg.arbitration_id
        if msg.is_extended_id or msg.is_remote_frame:
            self.rejected["wrong_format"] += 1
            return
        if cid == self.tpdo_id:
            if len(msg.data) != self._tpdo.size:
                self.rejected["wrong_length"] += 1
                self._crank.rejected_since = (f"TPDO1 0x{cid:03X} frames of {len(msg.data)} bytes arrive, but the "
                                              f"mapping in force has {self._tpdo.size} ({self.rejected['wrong_length']} "
                                              "rejected): the drive's mapping is not the one read back")
                return
            self._crank.rejected_since = None
            v = self._tpdo.unpack_from(msg.data)
            sw_at, pos_at, cur_at = self._tpdo_at
            sw, pos = v[sw_at], v[pos_at]
            self.statusword = sw
            if cur_at is None:
                self.current_actual = math.nan
            elif self._tpdo_current == p402.CURRENT_ACTUAL:
                self.current_actual = p402.current_of_permille(v[cur_at], self.c.rated_current) * self.c.current_sign
            else:
                self.current_actual = p402.current_of_torque_permille(v[cur_at], self.c.torque_constant,
                                                                      self.rated_torque) * self.c.current_sign
            q = self.c.position_sign * (pos - self.c.position_offset) * self.rad_per_inc
            self._crank.put(q, True, now, self._crank.seq + 1)
            if self._answered != self._syncs:
                self._answered, self._answered_t = self._syncs, msg.timestamp   # answers the latest SYNC
        elif cid == self.hb_id:
            if len(msg.data) != 1:
                self.rejected["wrong_length"] += 1
                return
            self.nmt_state, self.t_heartbeat = msg.data[0] & 0x7F, now
            self.heartbeats += 1
            if self.nmt_state == NMT_BOOTUP:
                self.bootups += 1
        elif cid == self.emcy_id:
            if len(msg.data) != 8:
                self.rejected["wrong_length"] += 1
                return
            code = msg.data[0] | msg.data[1] << 8
            self.emcy_frames += 1
            self.emcy = p402.emcy_text(code) if code else self.emcy     # 0x0000 (error reset) keeps the fault's text
        elif cid == self.rpdo_id:
            self.foreign_rpdos += 1            # own frames never come back (TappedBus drops echoes)
        elif cid == self.sdo_rx_id:
            self.sdo_in_loop += 1              # an answer (to the stop's own SDO, or to another client's request)
        elif cid == 0x600 + self.c.node_id:
            self.sdo_in_loop += 1
            self._foreign(f"an SDO request to {self.c.node_name}", msg)
        elif cid == NMT_ID:
            self._foreign("an NMT command", msg)
        elif cid == self.sync_id:
            self._foreign("a second SYNC producer", msg)

    def _foreign(self, what: str, msg: can.Message) -> None:
        """A frame only this master may send came from another node: it can take the drive out of
        OPERATIONAL, rewrite its scaling or step it out of turn. Stop, naming the frame."""
        self.foreign_frames += 1
        if self.foreign_first is None:
            self.foreign_first = (f"{what} from another node on the bus: {msg.arbitration_id:03X}#"
                                  f"{bytes(msg.data).hex().upper()}")

    def update(self, r: Reading, roles: frozenset[str], now: float) -> None:
        r.crank_angle = self._crank
        sw = self.statusword
        if sw is None:
            r.drive_state = DriveState.UNKNOWN
        else:
            st = p402.decode_statusword(sw)
            r.drive_state = _DRIVE_STATE[st]
        r.fault = (self.emcy or f"statusword 0x{sw:04X}, no EMCY received") if r.drive_state is DriveState.FAULT else None
        r.measured_current = self.current_actual
        r.answered, r.answered_t = self._answered, self._answered_t
        r.alarm = self._alarm(now)

    def _alarm(self, now: float) -> str | None:
        name = self.c.node_name
        if self.foreign_first is not None:
            return self.foreign_first
        if self.foreign_rpdos:
            return f"a second master on RPDO1 0x{self.rpdo_id:03X} of {name}"
        if self._started:
            age = (now - self.t_heartbeat) * 1000
            if age > self.c.heartbeat_timeout_ms:
                return (f"{name}: heartbeat lost ({age:.0f} ms since the last, limit "
                        f"device.cia402.heartbeat_timeout_ms = {self.c.heartbeat_timeout_ms:g})")
            if self.bootups:
                return f"{name}: boot-up message during the run (the drive restarted)"
            if self.nmt_state is not None and self.nmt_state != NMT_OPERATIONAL:
                return f"{name}: left OPERATIONAL (NMT state {NMT_STATE_NAMES.get(self.nmt_state, self.nmt_state)})"
        return None

    # -- send ----------------------------------------------------------------------
    def command(self, cmd: DriveCommand, cycle: int) -> int:
        """RPDO1 for the next SYNC (and this controller's heartbeat when it is due); the token is that
        SYNC's number (Reading.answered shows it once a TPDO1 came after it)."""
        state = p402.decode_statusword(self.statusword) if self.statusword is not None else State.SWITCH_ON_DISABLED
        torque = 0
        if cmd.quick_stop:
            cw = int(Cw.QUICK_STOP)
        elif cmd.fault_reset:
            cw = 0 if self._last_cw & 0x80 else int(Cw.FAULT_RESET)     # a rising edge each second call
        elif not cmd.enable:
            cw = int(Cw.DISABLE_VOLTAGE)      # to SWITCH ON DISABLED: no torque, power stage off
        else:
            cw = int(p402.step_towards_enabled(state))
            if state is State.OPERATION_ENABLED:
                torque = self.c.current_sign * p402.torque_permille(cmd.current, self.c.torque_constant, self.rated_torque)
        self._last_cw = cw
        self._heartbeat()
        self.port.send(self.rpdo_id, self._rpdo_pack(cw, torque))
        return self._syncs + 1

    def _heartbeat(self) -> None:
        """This controller's heartbeat (NMT state OPERATIONAL), from the loop: the drive's consumer
        heartbeat stops the drive when the loop stops."""
        if not self._started:
            return
        # lockstep: on experiment time (one SYNC per command), as the emulated drive then counts it
        now = self._syncs * self.exp.dt if self.lockstep else time.monotonic()
        if now >= self._next_master_hb:
            self._next_master_hb = now + self._hb_period
            self.port.send(self.master_hb_id, b"\x05")
            self.master_heartbeats += 1

    def on_sync(self) -> None:
        self._syncs += 1

    def forget_sequences(self) -> None:
        self._answered = None

    # -- the stop (DeviceSet.stop) ---------------------------------------------------
    def stop_wait_s(self) -> float:
        """How long the stop may hold the quick stop before disabling: the ramp's bound (in lockstep the
        rig advances the ramp one period per SYNC, and the stop sends one per period)."""
        return self.c.stop_timeout_s if self._started else 0.0

    def stopped(self) -> bool:
        """The quick stop is over: the drive left OPERATION ENABLED and either disabled itself after the
        ramp (option codes 1, 2), reports the axis stopped in QUICK STOP ACTIVE (bit 10, codes 5, 6),
        or is in FAULT."""
        if self.statusword is None:
            return False
        st = p402.decode_statusword(self.statusword)
        if st is State.QUICK_STOP_ACTIVE:
            return bool(self.statusword & p402.SW_TARGET_REACHED)
        return st not in (State.OPERATION_ENABLED, State.FAULT_REACTION)

    def stop(self) -> None:
        """Disable voltage also by SDO (expedited 0x6040 = 0): it reaches a drive that is no longer
        OPERATIONAL, where RPDOs are not processed."""
        n = self.c.node_id
        self.port.send(0x600 + n, bytes((0x2B, p402.CONTROLWORD & 0xFF, p402.CONTROLWORD >> 8, 0, 0, 0, 0, 0)))

    @classmethod
    def measurement_model(cls, exp) -> dict:
        c = exp.device.cia402
        rpi = 2.0 * math.pi / c.counts_per_crank_rev
        kt, rt = c.torque_constant, c.rated_torque
        return {"crank_angle": lambda q: math.floor(q / rpi + 0.5) * rpi,            # whole increments (0x6064)
                "current": lambda i: p402.current_of_torque_permille(p402.torque_permille(i, kt, rt), kt, rt)}

    def stats(self) -> dict:
        return {"frames_rejected": dict(self.rejected), "frames_lost": 0, "mode": self.mode.name if self.mode else None,
                "heartbeats": self.heartbeats, "emcy_frames": self.emcy_frames, "last_emcy": self.emcy,
                "syncs": self._syncs, "sdo_frames_in_loop": self.sdo_in_loop, "max_torque_permille": self.limit_permille,
                "rated_torque_Nm": self.rated_torque, "mapping": self.mapping, "watchdog": self.watchdog,
                "master_heartbeats": self.master_heartbeats, "startup": list(self.startup)}
