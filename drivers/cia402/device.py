"""A CiA 402 servo drive on CANopen as the loop's drive (and crank-angle) backend.

Start-up (`start`, before the loop, through the `canopen` package: its object dictionary from the
EDS, its SDO client and PDO maps): NMT pre-operational -> device type must be CiA 402 -> motor rated
current must match [device.cia402] rated_current -> torque mode chosen from supported drive modes
(0x6502: cyclic synchronous torque, else profile torque) -> max torque (0x6072) set from the
controller's current limit -> RPDO1 = controlword + target torque, TPDO1 = statusword + position
actual + current actual, both synchronous (transmission type 1) -> SYNC COB-ID and producer
heartbeat written -> NMT operational, and the heartbeat must say so.

In the loop (a fast path, no canopen objects): command() sends RPDO1, the SYNC that DeviceSet sends
next applies it and makes the drive answer with TPDO1. The CiA 402 state machine is walked one
transition per command (shutdown -> switch on -> enable operation); the torque target is non-zero
only in OPERATION ENABLED. EMCY frames name the fault in the stop reason; a heartbeat that stops or
leaves OPERATIONAL raises an alarm.
"""
from __future__ import annotations

import math
import struct
import time
from pathlib import Path

import can

from drivers.cia402 import profile as p402
from drivers.cia402.profile import Cw, Mode, State
from drivers.device import Device, DeviceError, DriveCommand, DriveState, Port, Reading, Sample

DEFAULT_EDS = Path(__file__).with_name("crane_drive.eds")
_RPDO = struct.Struct("<Hh")        # controlword, target torque [per mille]
_TPDO = struct.Struct("<Hih")       # statusword, position actual [inc], current actual [per mille]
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
                self.net.notify(msg.arbitration_id, msg.data, msg.timestamp)

    def stop(self) -> None:
        self._stop.set()
        self.thread.join(1.0)


def eds_path(cfg) -> Path:
    return Path(cfg.eds) if cfg.eds else DEFAULT_EDS


class Cia402Drive(Device):
    name = "cia402"

    def __init__(self, exp, port: Port, lockstep: bool = False):
        c = exp.device.cia402
        self.c, self.port, self.exp = c, port, exp
        n = c.node_id
        self.tpdo_id, self.rpdo_id, self.hb_id, self.emcy_id = 0x180 + n, 0x200 + n, 0x700 + n, 0x80 + n
        self.sdo_rx_id = 0x580 + n
        self.rx_ids = frozenset({self.tpdo_id, self.hb_id, self.emcy_id, self.sdo_rx_id, 0x600 + n, self.rpdo_id})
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
        self._syncs = 0                               # SYNCs sent (the token of the command they apply)
        self._answered: int | None = None
        self._answered_t = math.nan
        self._last_cw = 0
        self._started = False
        self.limit_permille = 0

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
        for idx in (p402.CONTROLWORD, p402.STATUSWORD_IDX, p402.TARGET_TORQUE, p402.POSITION_ACTUAL, 0x1400, 0x1600,
                    0x1800, 0x1A00):
            if idx not in od:
                raise DeviceError(f"device.cia402.eds: {eds.name} has no object 0x{idx:04X}: not a CiA 402 drive "
                                  "with one RPDO and one TPDO")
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
            while True:                                  # the drive may still be booting: ask until the deadline
                node.nmt.send_command(0x80)              # enter pre-operational (SDO and PDO set-up allowed)
                try:
                    dtype = self._sdo_int(node, p402.DEVICE_TYPE)
                    break
                except canopen.SdoCommunicationError:
                    if time.monotonic() > deadline:
                        raise
                    time.sleep(0.1)
            if dtype & 0xFFFF != 402:
                raise DeviceError(f"{name}: device type 0x{dtype:08X} is not CiA 402 (low word {dtype & 0xFFFF})")
            step = "reading motor rated current 0x6075"
            rated_ma = self._sdo_int(node, p402.MOTOR_RATED_CURRENT)
            if abs(rated_ma - c.rated_current * 1000) > 0.5:
                raise DeviceError(f"device.cia402.rated_current = {c.rated_current} A, but the drive's motor rated "
                                  f"current (0x6075) is {rated_ma} mA: target torque would be scaled wrongly")
            step = "reading supported drive modes 0x6502"
            supported = self._sdo_int(node, p402.SUPPORTED_MODES) if p402.SUPPORTED_MODES in od else 0
            self.mode = self._choose_mode(supported)
            limit = self.exp.controller.current_limit
            self.limit_permille = p402.torque_permille(limit, c.rated_current)
            if not 0 < self.limit_permille <= 32767:
                raise DeviceError(f"controller.current_limit = {limit} A is {self.limit_permille} per mille of "
                                  f"rated_current {c.rated_current} A: outside the int16 target torque")
            step = "writing max torque 0x6072"
            node.sdo[p402.MAX_TORQUE].raw = self.limit_permille
            step = "writing modes of operation 0x6060"
            node.sdo[p402.MODES_OF_OPERATION].raw = int(self.mode)
            if p402.MODES_DISPLAY in od:
                shown = node.sdo[p402.MODES_DISPLAY].raw
                if shown != int(self.mode):
                    raise DeviceError(f"{name}: modes of operation display (0x6061) shows {shown} after writing "
                                      f"{int(self.mode)} ({self.mode.name})")
            step = "writing the PDO mapping (0x1400/0x1600, 0x1800/0x1A00)"
            self._map_pdos(node)
            step = "writing COB-ID SYNC 0x1005"
            if p402.SYNC_COB_ID in od:
                node.sdo[p402.SYNC_COB_ID].raw = self.exp.device.sync.cob_id
            step = "writing producer heartbeat time 0x1017"
            node.sdo[p402.HEARTBEAT_TIME].raw = c.heartbeat_ms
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
            raise DeviceError(f"{name}: {step}: no SDO answer ({exc}): is the drive powered, on this bus, "
                              f"at node id {c.node_id} and the same bitrate?") from None
        except (can.CanError, OSError) as exc:
            raise DeviceError(f"{name}: {step}: bus error {exc}") from None
        finally:
            pump.stop()
        self.nmt_state, self.t_heartbeat = NMT_OPERATIONAL, time.monotonic()
        self._started = True

    @staticmethod
    def _sdo_int(node, index: int, sub: int = 0) -> int:
        var = node.sdo[index] if sub == 0 else node.sdo[index][sub]
        return int(var.raw)

    def _choose_mode(self, supported: int) -> Mode:
        want = self.c.mode
        cst, pt = Mode.CYCLIC_SYNC_TORQUE, Mode.PROFILE_TORQUE
        if want == "cst" or (want == "auto" and supported & cst.supported_bit):
            if not supported & cst.supported_bit:
                raise DeviceError(f"device.cia402.mode = \"cst\": the drive does not support cyclic synchronous "
                                  f"torque (supported drive modes 0x6502 = 0x{supported:08X}); try \"profile_torque\"")
            return cst
        if not supported & pt.supported_bit:
            raise DeviceError(f"{self.c.node_name} supports neither cyclic synchronous torque nor profile torque "
                              f"(supported drive modes 0x6502 = 0x{supported:08X})")
        return pt

    def _map_pdos(self, node) -> None:
        node.rpdo.read()
        node.tpdo.read()
        r, t = node.rpdo[1], node.tpdo[1]
        r.clear()
        r.add_variable(p402.CONTROLWORD)
        r.add_variable(p402.TARGET_TORQUE)
        r.cob_id, r.trans_type, r.enabled = self.rpdo_id, 1, True
        t.clear()
        t.add_variable(p402.STATUSWORD_IDX)
        t.add_variable(p402.POSITION_ACTUAL)
        t.add_variable(p402.CURRENT_ACTUAL)
        t.cob_id, t.trans_type, t.enabled = self.tpdo_id, 1, True
        r.save()
        t.save()

    # -- receive -----------------------------------------------------------------
    def handle(self, msg: can.Message, now: float) -> None:
        cid = msg.arbitration_id
        if msg.is_extended_id or msg.is_remote_frame:
            self.rejected["wrong_format"] += 1
            return
        if cid == self.tpdo_id:
            if len(msg.data) != _TPDO.size:
                self.rejected["wrong_length"] += 1
                return
            sw, pos, cur = _TPDO.unpack_from(msg.data)
            self.statusword = sw
            self.current_actual = p402.current_of_permille(cur, self.c.rated_current) * self.c.current_sign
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
            self.emcy = p402.emcy_text(code) if code else self.emcy
        elif cid == self.rpdo_id:
            self.foreign_rpdos += 1            # own frames never come back (TappedBus drops echoes)
        elif cid == 0x600 + self.c.node_id or cid == self.sdo_rx_id:
            self.sdo_in_loop += 1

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
        """RPDO1 for the next SYNC; the token is that SYNC's number (Reading.answered shows it once a
        TPDO1 came after it)."""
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
                torque = self.c.current_sign * p402.torque_permille(cmd.current, self.c.rated_current)
        self._last_cw = cw
        self.port.send(self.rpdo_id, _RPDO.pack(cw, torque))
        return self._syncs + 1

    def on_sync(self) -> None:
        self._syncs += 1

    def forget_sequences(self) -> None:
        self._answered = None

    @classmethod
    def measurement_model(cls, exp) -> dict:
        c = exp.device.cia402
        rpi = 2.0 * math.pi / c.counts_per_crank_rev
        return {"crank_angle": lambda q: math.floor(q / rpi + 0.5) * rpi,            # whole increments (0x6064)
                "current": lambda i: p402.current_of_permille(p402.torque_permille(i, c.rated_current), c.rated_current)}

    def stats(self) -> dict:
        return {"frames_rejected": dict(self.rejected), "frames_lost": 0, "mode": self.mode.name if self.mode else None,
                "heartbeats": self.heartbeats, "emcy_frames": self.emcy_frames, "last_emcy": self.emcy,
                "syncs": self._syncs, "sdo_frames_in_loop": self.sdo_in_loop, "max_torque_permille": self.limit_permille}
