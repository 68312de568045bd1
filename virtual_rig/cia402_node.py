"""The emulated CiA 402 servo drive: strict, so a master's mistake shows here before a real drive
is powered. CiA 301 (NMT, SDO, PDO, SYNC, heartbeat, EMCY) and CiA 402 (the drive state machine,
torque modes, quick stop option codes, abort connection) as the standards define them:

| what                  | behaviour                                                                    |
|-----------------------|------------------------------------------------------------------------------|
| NMT                   | boot-up (0x700+n, 0x00) at power-on and after reset node / reset communication, |
|                       | which restore the object dictionary's defaults (all of it / 0x1000-0x1FFF)    |
| SDO                   | answered in PRE-OPERATIONAL and OPERATIONAL only; writes to 0x6040 and 0x6071 |
|                       | act like PDO ones; 0x6041, 0x6061, 0x6064, 0x606C, 0x6077, 0x6078, 0x603F,    |
|                       | 0x1001 read the drive's live state; bad values abort with CiA 301 codes       |
| PDO                   | only in OPERATIONAL; decoded and encoded by the mapping in force (0x1600,     |
|                       | 0x1A00), which may change only while the PDO is invalid and its sub 0 is 0;   |
|                       | RPDOs of transmission type 0-240 act at the next SYNC, TPDO1 answers SYNC     |
| heartbeat             | produced only once 0x1017 is non-zero; consumed per 0x1016 (monitoring starts |
|                       | with the producer's first heartbeat); a lost one: EMCY 0x8130 and 0x6007      |
| state machine         | drivers/cia402/profile.py: every transition; FAULT REACTION ACTIVE ramps      |
|                       | down, then FAULT; fault reset on a rising edge of bit 7, in FAULT only        |
| torque                | only in OPERATION ENABLED and a supported mode (0x6060 in 0x6502); per mille  |
|                       | of the motor rated torque 0x6076, made by the motor's own K_t                 |
| stop                  | quick stop per 0x605A (ramp 0x6084 or 0x6085, then switch on disabled or stay)|
|                       | disable voltage / shutdown: the power stage off, the axis coasts (unless the  |
|                       | rig's [drive.cia402] gives it a holding brake)                                |
| leaving OPERATIONAL   | while enabled: the 0x6007 reaction (CiA 402 abort connection)                 |

[drive.cia402] (virtual_rig/drive.py EmulatedCia402Config) makes it behave like other drives:
a fixed mapping, profile torque only, a rated torque != K_t * rated current, 0x60C2 required.
A node turns frames into calls on the rig's pure drive model (its power stage); nothing physical
is computed here. A frame it cannot take is counted and dropped, never raised.
"""
from __future__ import annotations

import math
import struct

import can

from drivers.cia402 import profile as p402
from drivers.cia402.device import eds_path
from drivers.cia402.profile import State
from drivers.protocol_v1.codec import FaultCode, RigState
from virtual_rig.nodes import RigNode

NMT_CODE = {"INITIALISING": 0x00, "STOPPED": 0x04, "OPERATIONAL": 0x05, "PRE-OPERATIONAL": 0x7F}
# The drive model's faults and the EMCY code the drive sends for them
EMCY_OF = {FaultCode.WATCHDOG: 0x8250, FaultCode.TRAVEL_END_STOP: 0xFF01, FaultCode.INJECTED: 0xFF02,
           FaultCode.COUNTER_CONFLICT: 0x8250}
_MODE_BITS = {"cst+pt": (1 << 9) | (1 << 3), "cst": 1 << 9, "pt": 1 << 3}
_INT = {0x0001: "?", 0x0002: "b", 0x0003: "h", 0x0004: "i", 0x0005: "B", 0x0006: "H", 0x0007: "I"}
# CiA 301 SDO abort codes
ABORT_READ_ONLY, ABORT_NO_OBJECT, ABORT_CANNOT_MAP, ABORT_MAP_LENGTH = 0x06010002, 0x06020000, 0x06040041, 0x06040042
ABORT_VALUE_RANGE, ABORT_DEVICE_STATE, ABORT_GENERAL = 0x06090030, 0x08000022, 0x08000000
PDO_INVALID = 0x80000000
# objects read from the drive's state, never from the store
LIVE = frozenset({p402.STATUSWORD_IDX, p402.MODES_DISPLAY, p402.POSITION_ACTUAL, p402.VELOCITY_ACTUAL,
                  p402.TORQUE_ACTUAL, p402.CURRENT_ACTUAL, p402.ERROR_CODE, p402.ERROR_REGISTER})


class Cia402Node(RigNode):
    drive = True

    def __init__(self, rig):
        import canopen
        from canopen.sdo import SdoAbortedError
        self._abort = SdoAbortedError
        self.rig = rig
        c = self.c = rig.exp.device.cia402
        self.sim = rig.exp.drive.cia402
        n = self.n = c.node_id
        od = canopen.import_od(str(eds_path(c)), n)
        self._customise(od)
        self.od = od
        self._indices = frozenset(od.indices if hasattr(od, "indices") else od.keys())
        self.node = canopen.LocalNode(n, od)
        self.node._write_callbacks.remove(self.node.nmt.on_write)   # NMT and heartbeat are this node's own
        self.node.add_read_callback(self._on_read)
        self.node.add_write_callback(self._on_write)
        self.net = canopen.Network(_SendOnly(rig))
        self.net.add_node(self.node)
        # NMT, SDO, RPDO1, and every other node's heartbeat (the consumer heartbeat's producer)
        self.rx_ids = frozenset({0x000, 0x600 + n, 0x200 + n} | {0x700 + i for i in range(1, 128) if i != n})
        self.k_t = rig.exp.rig.torque_constant       # the motor's own torque constant [N m/A]
        self.rad_per_inc = 2.0 * math.pi / c.counts_per_crank_rev
        self.rejected = {"nmt": 0, "sdo": 0, "rpdo_length": 0, "rpdo_not_operational": 0, "error": 0}
        self.emcy_sent = self.sdo_requests = self.rpdos = self.boots = 0
        self.last_emcy: int | None = None
        self.consumer_timeouts = 0
        self.abort_reactions = 0
        self.t_master_heartbeat: float | None = None    # monotonic [s]: the consumed producer's last heartbeat
        self.t_consumer_timeout: float | None = None    # ... and when its loss was acted on
        self._power_on()

    # -- the object dictionary as this drive has it -------------------------------------
    def _customise(self, od) -> None:
        sim, c = self.sim, self.c
        if p402.SUPPORTED_MODES in od:
            od[p402.SUPPORTED_MODES].default = _MODE_BITS[sim.modes]
        if p402.MOTOR_RATED_TORQUE in od:
            od[p402.MOTOR_RATED_TORQUE].default = sim.rated_torque_mNm or round(
                self.rig.exp.rig.torque_constant * self._default(od, p402.MOTOR_RATED_CURRENT, c.rated_current * 1000))
        if sim.fixed_mapping:
            for idx in (p402.RPDO1_MAP, p402.TPDO1_MAP):
                if idx in od:
                    for var in od[idx].values():
                        var.access_type = "ro"
            if sim.fixed_tpdo_torque and p402.TPDO1_MAP in od:
                od[p402.TPDO1_MAP][3].default = 0x60770010

    @staticmethod
    def _default(od, index, fallback):
        return od[index].default if index in od and od[index].default is not None else fallback

    def _raw(self, index: int, sub: int = 0) -> bytes:
        """A stored object's bytes, cached: the drive reads its configuration every tick, and canopen's
        get_data costs microseconds a call (the cache follows every write and reset)."""
        key = (index, sub)
        b = self._cache.get(key)
        if b is None:
            b = self.node.get_data(index, sub)
            if index not in LIVE:
                self._cache[key] = b
        return b

    def _u(self, index: int, sub: int = 0, signed: bool = False) -> int:
        return int.from_bytes(self._raw(index, sub), "little", signed=signed)

    def _has(self, index: int) -> bool:
        return index in self._indices

    # -- power-on, NMT --------------------------------------------------------------------
    def _power_on(self) -> None:
        self._cache: dict[tuple[int, int], bytes] = {}
        self.node.data_store.clear()
        self._reset_application()
        self._reset_communication()

    def _reset_application(self) -> None:
        for idx in [i for i in self.node.data_store if i >= 0x2000]:
            del self.node.data_store[idx]
        self._cache.clear()
        self.state = State.SWITCH_ON_DISABLED
        self._cw = 0
        self._target = 0
        self._error_code = 0
        self._fault_reaction_code: int | None = None
        self._profile_current = 0.0
        d = self.rig.drive
        d.watchdog_on = False          # the master is watched by the consumer heartbeat (and rpdo_timeout_ms)
        if d.state == RigState.FAULT:
            d.state, d.fault_code = RigState.DISABLED, FaultCode.NONE
        d.power_off(self.sim.holding_brake)

    def _reset_communication(self) -> None:
        for idx in [i for i in self.node.data_store if 0x1000 <= i < 0x2000]:
            del self.node.data_store[idx]
        self._cache.clear()
        self.nmt = "INITIALISING"
        self._pending: bytes | None = None
        self._next_hb = 0.0
        self._consumer_t: float | None = None     # the last heartbeat of the consumed producer
        self._tpdo_syncs = 0
        self._maps: dict[int, tuple] = {}
        self._boot_pending = True                 # sent on the next periodic(): boot-up, then PRE-OPERATIONAL
        self._next_length_emcy = 0.0
        if self._has(p402.SYNC_COB_ID):
            self.rig.sync_id = self._u(p402.SYNC_COB_ID) & 0x7FF   # the SYNC this drive consumes (0x1005)

    def _nmt(self, data: bytes, now: float) -> None:
        if len(data) != 2:
            self.rejected["nmt"] += 1
            return
        cmd, target = data[0], data[1]
        if target not in (0, self.n):
            return
        before = self.nmt
        if cmd == 0x01:
            self.nmt = "OPERATIONAL"
        elif cmd == 0x02:
            self.nmt = "STOPPED"
        elif cmd == 0x80:
            self.nmt = "PRE-OPERATIONAL"
        elif cmd == 0x81:
            self._abort_connection(now, "reset node")
            self._reset_application()
            self._reset_communication()
        elif cmd == 0x82:
            self._abort_connection(now, "reset communication")
            self._reset_communication()
        else:
            self.rejected["nmt"] += 1
            return
        if before == "OPERATIONAL" and self.nmt in ("STOPPED", "PRE-OPERATIONAL"):
            self._pending = None
            self._abort_connection(now, f"NMT {self.nmt}")
        if self.nmt != before:
            self._next_hb = 0.0                   # heartbeat at once on a state change

    # -- SDO: live objects and checked writes -------------------------------------------
    def _on_read(self, index: int, subindex: int, od):
        d = self.rig.drive
        if index == p402.STATUSWORD_IDX:
            return self.statusword
        if index == p402.MODES_DISPLAY:
            return self._mode()
        if index == p402.POSITION_ACTUAL:
            return self._position()
        if index == p402.VELOCITY_ACTUAL:
            return round(self.rig.plant.state.q_dot * self.c.position_sign / self.rad_per_inc)
        if index == p402.TORQUE_ACTUAL:
            return _clamp16(round(d.current * self.k_t * 1000.0 / self._rated_torque()))
        if index == p402.CURRENT_ACTUAL:
            return _clamp16(round(d.current * 1000.0 / self._rated_current()))
        if index == p402.ERROR_CODE:
            return self._error_code
        if index == p402.ERROR_REGISTER:
            return 0x01 if self._error_code else 0
        return None

    def _on_write(self, index: int, subindex: int, od, data: bytes):
        self._check_write(index, subindex, od, data)
        self._cache[(index, subindex)] = bytes(data)           # accepted: LocalNode stores it next

    def _check_write(self, index: int, subindex: int, od, data: bytes):
        v = od.decode_raw(data)
        if index in (p402.RPDO1_MAP, p402.TPDO1_MAP):
            self._check_map_write(index, subindex, v)
        elif index in (p402.RPDO1_COMM, p402.TPDO1_COMM):
            if subindex == 1:
                cur = self._u(index, 1)
                if not cur & PDO_INVALID and not v & PDO_INVALID and (v & 0x7FF) != (cur & 0x7FF):
                    raise self._abort(ABORT_VALUE_RANGE)      # a valid PDO's COB-ID cannot change
                if index == p402.RPDO1_COMM and v & 0x7FF != 0x200 + self.n and not v & PDO_INVALID:
                    raise self._abort(ABORT_VALUE_RANGE)      # this emulation listens on 0x200 + node id only
            elif subindex == 2 and 241 <= v <= 251:
                raise self._abort(ABORT_VALUE_RANGE)          # reserved transmission types
            self._maps.pop(index, None)
        elif index == p402.MODES_OF_OPERATION:
            if v not in (0, int(p402.Mode.PROFILE_TORQUE), int(p402.Mode.CYCLIC_SYNC_TORQUE)) or \
                    (v and not self._supported() & p402.Mode(v).supported_bit):
                raise self._abort(ABORT_VALUE_RANGE)
        elif index == p402.QUICK_STOP_OPTION and v not in p402.QS_OPTION_CODES:
            raise self._abort(ABORT_VALUE_RANGE)
        elif index == p402.ABORT_CONNECTION and v not in p402.ABORT_CONNECTION_OPTIONS:
            raise self._abort(ABORT_VALUE_RANGE)
        elif index == p402.SYNC_COB_ID:
            self.rig.sync_id = v & 0x7FF                      # the rig takes SYNC where the drive does
        elif index == p402.CONSUMER_HEARTBEAT:
            self._consumer_t = None                           # monitoring starts with the next heartbeat
        elif index == p402.CONTROLWORD:
            self._controlword(v, self._now())
        elif index == p402.TARGET_TORQUE:
            self._target = v
            self._follow(self._now())

    def _check_map_write(self, index: int, subindex: int, v: int) -> None:
        comm = p402.RPDO1_COMM if index == p402.RPDO1_MAP else p402.TPDO1_COMM
        if not self._u(comm, 1) & PDO_INVALID:
            raise self._abort(ABORT_DEVICE_STATE)             # CiA 301: invalidate the PDO first
        if subindex == 0:
            entries = [self._u(index, k) for k in range(1, v + 1)] if v else []
            if v > len(self.od[index]) - 1:
                raise self._abort(ABORT_VALUE_RANGE)
            if sum(e & 0xFF for e in entries) > 64:
                raise self._abort(ABORT_MAP_LENGTH)
            for e in entries:
                self._mappable(e, rx=index == p402.RPDO1_MAP)
        else:
            if self._u(index, 0):
                raise self._abort(ABORT_DEVICE_STATE)         # CiA 301: sub 0 to 0 before changing entries
            if v:
                self._mappable(v, rx=index == p402.RPDO1_MAP)
        self._maps.pop(index, None)

    def _mappable(self, entry: int, rx: bool) -> None:
        idx, sub, bits = entry >> 16, (entry >> 8) & 0xFF, entry & 0xFF
        try:
            var = self.od[idx] if sub == 0 and idx in self.od and not hasattr(self.od[idx], "subindices") \
                else self.od[idx][sub]
        except (KeyError, TypeError):
            raise self._abort(ABORT_CANNOT_MAP) from None
        if not var.pdo_mappable or len(var) != bits or (rx and not var.writable) or (not rx and not var.readable):
            raise self._abort(ABORT_CANNOT_MAP)

    def _mapping(self, index: int) -> tuple:
        """((index, sub, struct char), ...) of the mapping in force, and its size in bytes."""
        m = self._maps.get(index)
        if m is None:
            entries, size = [], 0
            for k in range(1, self._u(index, 0) + 1):
                e = self._u(index, k)
                idx, sub, bits = e >> 16, (e >> 8) & 0xFF, e & 0xFF
                var = self.od[idx] if not hasattr(self.od[idx], "subindices") else self.od[idx][sub]
                entries.append((idx, sub, _INT.get(var.data_type, "x" * (bits // 8))))
                size += bits // 8
            m = self._maps[index] = (tuple(entries), size, struct.Struct("<" + "".join(ch for *_, ch in entries)))
        return m

    # -- frames in ------------------------------------------------------------------------
    def on_frame(self, msg, now) -> bool:
        try:
            self._frame(msg, now)
        except Exception:            # nothing a frame carries may stop the drive's emulation
            self.rejected["error"] += 1
        return False

    def _frame(self, msg, now) -> None:
        cid, data = msg.arbitration_id, bytes(msg.data)
        self._t = now
        if msg.is_extended_id or msg.is_remote_frame:
            return
        if cid == 0x000:
            self._nmt(data, now)
        elif cid == 0x600 + self.n:
            if self.nmt not in ("PRE-OPERATIONAL", "OPERATIONAL") or len(data) != 8:
                self.rejected["sdo"] += 1
                return
            self.sdo_requests += 1
            self.net.notify(cid, data, msg.timestamp)          # the SDO server answers through _SendOnly
        elif cid == 0x200 + self.n:
            if self.nmt != "OPERATIONAL" or self._u(p402.RPDO1_COMM, 1) & PDO_INVALID:
                self.rejected["rpdo_not_operational"] += 1
                return
            size = self._mapping(p402.RPDO1_MAP)[1]
            if len(data) < size:                               # CiA 301: not processed, EMCY 0x8210
                self.rejected["rpdo_length"] += 1
                if now >= self._next_length_emcy:
                    self._next_length_emcy = now + 0.1         # at most 10/s: a flood must not flood back
                    self._emcy(0x8210, register=0x11)
                return
            data = data[:size]                                 # longer: the mapped bytes are used
            self.rpdos += 1
            self.rig.drive.last_cmd_time = now
            if self._u(p402.RPDO1_COMM, 2) <= 240:
                self._pending = data                           # synchronous: acts on the next SYNC
            else:
                self._rpdo(data, now)
        elif 0x700 < cid < 0x780 and len(data) == 1:
            hb = self._u(p402.CONSUMER_HEARTBEAT, 1) if self._has(p402.CONSUMER_HEARTBEAT) else 0
            if hb and (hb >> 16) & 0x7F == cid - 0x700 and data[0] & 0x7F != 0x00:
                came = self.rig.arrival(msg, now)              # a busy rig must not make it late
                self._consumer_t = self._clock(came)
                self.t_master_heartbeat = came

    def _rpdo(self, data: bytes, now: float) -> None:
        entries, _, st = self._mapping(p402.RPDO1_MAP)
        cw = None
        for (idx, sub, _), v in zip(entries, st.unpack(data)):
            if idx == p402.CONTROLWORD:
                cw = v
            elif idx == p402.TARGET_TORQUE:
                self._target = v
            else:
                var = self.od[idx] if not hasattr(self.od[idx], "subindices") else self.od[idx][sub]
                self.node.data_store.setdefault(idx, {})[sub] = self._cache[(idx, sub)] = var.encode_raw(v)
        if cw is not None:
            self.node.data_store.setdefault(p402.CONTROLWORD, {})[0] = self._cache[(p402.CONTROLWORD, 0)] = \
                struct.pack("<H", cw)
            self._controlword(cw, now)
        self._follow(now)

    def on_sync(self, now) -> None:
        try:
            self._t = now
            data, self._pending = self._pending, None
            if data is not None:
                self._rpdo(data, now)
        except Exception:
            self.rejected["error"] += 1

    # -- the drive ------------------------------------------------------------------------
    def _now(self) -> float:
        return getattr(self, "_t", 0.0)

    def _clock(self, now: float) -> float:
        """The drive's watchdog clock [s]: wall time, or in lockstep experiment time (SYNCs x period),
        since the controller then sends its heartbeat on experiment time too."""
        return self.rig.syncs * self.rig.exp.dt if self.rig.run_cfg.lockstep else now

    def _supported(self) -> int:
        return self._u(p402.SUPPORTED_MODES) if self._has(p402.SUPPORTED_MODES) else _MODE_BITS[self.sim.modes]

    def _mode(self) -> int:
        return self._u(p402.MODES_OF_OPERATION, signed=True) if self._has(p402.MODES_OF_OPERATION) else 0

    def _rated_current(self) -> float:
        return self._u(p402.MOTOR_RATED_CURRENT) / 1000.0 if self._has(p402.MOTOR_RATED_CURRENT) else self.c.rated_current

    def _rated_torque(self) -> float:
        if self._has(p402.MOTOR_RATED_TORQUE):
            return self._u(p402.MOTOR_RATED_TORQUE) / 1000.0
        return self.k_t * self._rated_current()

    def _position(self) -> int:
        c = self.c
        pos = c.position_offset + c.position_sign * math.floor(self.rig.plant.state.q / self.rad_per_inc + 0.5)
        return ((pos + 2**31) % 2**32) - 2**31

    @property
    def statusword(self) -> int:
        sw = p402.STATUSWORD[self.state] | p402.SW_REMOTE
        if self.state in (State.SWITCHED_ON, State.OPERATION_ENABLED, State.QUICK_STOP_ACTIVE, State.FAULT_REACTION):
            sw |= p402.SW_VOLTAGE_ENABLED
        if self.state is State.QUICK_STOP_ACTIVE and self.rig.drive.ramp_done:
            sw |= p402.SW_TARGET_REACHED                       # in quick stop: the axis has stopped
        return sw

    def _qs_code(self) -> int:
        return self._u(p402.QUICK_STOP_OPTION, signed=True) if self._has(p402.QUICK_STOP_OPTION) else 2

    def _controlword(self, cw: int, now: float) -> None:
        prev = self.state
        new = p402.next_state(prev, cw, self._cw, self._qs_code())
        self._cw = cw
        if new is State.OPERATION_ENABLED and prev is not State.OPERATION_ENABLED:
            if self._mode() == int(p402.Mode.CYCLIC_SYNC_TORQUE) and self.sim.requires_interpolation_period and \
                    (not self._has(p402.INTERPOLATION_PERIOD) or self._u(p402.INTERPOLATION_PERIOD, 1) == 0):
                self._fault(0x6320, now)                       # parameter error: CST needs its period
                return
        if new is not prev:
            self._enter(new, prev, now)

    def _enter(self, new: State, prev: State, now: float) -> None:
        d, rig = self.rig.drive, self.rig
        self.state = new
        if new is State.OPERATION_ENABLED:
            self._profile_current = 0.0
            self._follow(now)
        elif new is State.QUICK_STOP_ACTIVE:
            code = self._qs_code()
            if code == 0:
                d.power_off(self.sim.holding_brake)            # no ramp: power off at once
                self.state = State.SWITCH_ON_DISABLED
            else:
                d.ramp_stop(self._decel(code))
        elif new is State.SWITCH_ON_DISABLED and prev is State.FAULT:
            d.state, d.fault_code, d.watchdog_tripped = RigState.DISABLED, FaultCode.NONE, False
            self._error_code = 0
            self._emcy(0x0000)                                 # the error is gone
        elif prev in (State.OPERATION_ENABLED, State.QUICK_STOP_ACTIVE):
            d.power_off(self.sim.holding_brake)                # 5, 8, 9, 12: the power stage off, the axis coasts
        rig.last_flags = self._cw

    def _decel(self, code: int) -> float:
        """The deceleration [rad/s^2] of quick stop option `code`: 0x6084 (slow down ramp), 0x6085
        (quick stop ramp), or at the current limit (codes 3, 4, 7, 8)."""
        idx = p402.PROFILE_DECELERATION if code in p402.QS_SLOW_DOWN_RAMP else p402.QUICK_STOP_DECELERATION
        if code in p402.QS_SLOW_DOWN_RAMP + p402.QS_QUICK_STOP_RAMP and self._has(idx) and self._u(idx):
            return self._u(idx) * self.rad_per_inc
        return 1e6                                             # as hard as the current limit allows

    def _follow(self, now: float) -> None:
        """OPERATION ENABLED: the power stage follows the target torque, in a supported torque mode only."""
        if self.state is not State.OPERATION_ENABLED:
            return
        d, mode = self.rig.drive, self._mode()
        current = 0.0
        if mode in (int(p402.Mode.PROFILE_TORQUE), int(p402.Mode.CYCLIC_SYNC_TORQUE)) and \
                self._supported() & p402.Mode(mode).supported_bit:
            torque = self._target * self._rated_torque() / 1000.0             # [N m]
            if self._has(p402.MAX_TORQUE):
                lim = self._u(p402.MAX_TORQUE) * self._rated_torque() / 1000.0
                torque = max(-lim, min(lim, torque))
            current = torque / self.k_t                                       # the motor's own K_t
            if self._has(p402.MAX_CURRENT):
                lim = self._u(p402.MAX_CURRENT) * self._rated_current() / 1000.0
                current = max(-lim, min(lim, current))
        was = d.state
        self.rig.apply(lambda: d.enable_torque(current, now))
        if was != RigState.ENABLED:
            d.brake = False

    def _fault(self, code: int, now: float, model: FaultCode | None = None) -> None:
        """A fault (transition 13): FAULT REACTION ACTIVE ramps down on the quick stop ramp, then FAULT
        (14). `model`: the power stage's own fault, if it was one."""
        if self.state in (State.FAULT, State.FAULT_REACTION):
            return
        d = self.rig.drive
        moving = self.state in (State.OPERATION_ENABLED, State.QUICK_STOP_ACTIVE)
        self._error_code = code
        self._emcy(code)
        d.state, d.current_cmd = RigState.FAULT, 0.0
        d.fault_code = model if model is not None else FaultCode.WATCHDOG if code & 0xFF00 in (0x8100, 0x8200) \
            else FaultCode.NONE
        if moving:
            self.state = State.FAULT_REACTION
            d.ramp_stop(self._decel(2))
        else:
            self.state = State.FAULT
            d.power_off(self.sim.holding_brake)

    def _abort_connection(self, now: float, why: str) -> None:
        """CiA 402 abort connection (heartbeat lost, NMT stopped / pre-operational / reset): 0x6007."""
        if self.state is not State.OPERATION_ENABLED:
            return
        self.abort_reactions += 1
        opt = self._u(p402.ABORT_CONNECTION, signed=True) if self._has(p402.ABORT_CONNECTION) else 1
        if opt == 1:
            self._fault(0x8130 if "heartbeat" in why else 0x8100, now)
        elif opt == 2:
            self._enter(State.SWITCH_ON_DISABLED, self.state, now)
        elif opt == 3:
            self._enter(State.QUICK_STOP_ACTIVE, self.state, now)

    def _emcy(self, code: int, register: int | None = None) -> None:
        reg = (0x01 if code else 0x00) if register is None else register
        self.rig.send(0x80 + self.n, struct.pack("<HB5s", code, reg, b"\0" * 5))
        self.emcy_sent += 1
        self.last_emcy = code

    def _tick(self, now: float) -> None:
        """The drive's own clock: ramps that end, model faults, the consumer heartbeat."""
        d = self.rig.drive
        if d.state == RigState.FAULT and self.state not in (State.FAULT, State.FAULT_REACTION):
            fc = FaultCode(d.fault_code)                       # the power stage's (end stop, injected)
            self._fault(EMCY_OF.get(fc, 0x1000), now, fc)
        t_rpdo = self.sim.rpdo_timeout_ms
        if t_rpdo > 0 and self.state is State.OPERATION_ENABLED and d.last_cmd_time is not None and \
                (now - d.last_cmd_time) * 1000.0 > t_rpdo:
            self._fault(0x8250, now, FaultCode.WATCHDOG)       # RPDO timeout
        if d.ramp_done and d.reaction == "ramp":
            if self.state is State.FAULT_REACTION:
                self.state = State.FAULT                       # 14
                d.power_off(self.sim.holding_brake)
            elif self.state is State.QUICK_STOP_ACTIVE and self._qs_code() not in p402.QS_STAY_ACTIVE:
                self.state = State.SWITCH_ON_DISABLED          # 12, by the drive itself
                d.power_off(self.sim.holding_brake)
        hb = self._u(p402.CONSUMER_HEARTBEAT, 1) if self._has(p402.CONSUMER_HEARTBEAT) else 0
        if hb & 0xFFFF and self._consumer_t is not None and (self._clock(now) - self._consumer_t) * 1000.0 > hb & 0xFFFF:
            self._consumer_t = None                            # reported once; monitoring restarts with the next
            self.consumer_timeouts += 1
            self.t_consumer_timeout = now
            self._emcy(0x8130)
            self._abort_connection(now, "heartbeat")

    # -- frames out -----------------------------------------------------------------------
    def publish(self, psd_sample, on_sync) -> None:
        try:
            if not on_sync or self.nmt != "OPERATIONAL" or self._u(p402.TPDO1_COMM, 1) & PDO_INVALID:
                return
            tt = self._u(p402.TPDO1_COMM, 2)
            if tt > 240:
                return                                         # event-driven: not an answer to SYNC
            self._tpdo_syncs += 1
            if tt and self._tpdo_syncs % tt:
                return
            entries, _, st = self._mapping(p402.TPDO1_MAP)
            values = [self._value(idx, sub) for idx, sub, _ in entries]
            self.rig.send(self._u(p402.TPDO1_COMM, 1) & 0x7FF, st.pack(*values))
            self.rig.encoder_frames += 1
        except Exception:
            self.rejected["error"] += 1

    def _value(self, idx: int, sub: int) -> int:
        if idx in LIVE:
            return self._on_read(idx, sub, None)
        var = self.od[idx] if not hasattr(self.od[idx], "subindices") else self.od[idx][sub]
        return var.decode_raw(self._raw(idx, sub))

    def periodic(self, now) -> None:
        self._t = now
        try:
            if self._boot_pending:
                self._boot_pending = False
                self.boots += 1
                self.rig.send(0x700 + self.n, b"\x00")          # boot-up
                self.nmt = "PRE-OPERATIONAL"
            self._tick(now)
            period = self._u(p402.HEARTBEAT_TIME) / 1000.0
            if period > 0 and now >= self._next_hb and not self.rig.heartbeat_lost:
                self.rig.send(0x700 + self.n, bytes((NMT_CODE[self.nmt],)))
                self._next_hb = now + period
        except Exception:
            self.rejected["error"] += 1

    def stats(self) -> dict:
        return {"cia402_state": self.state.value, "nmt_state": self.nmt, "emcy_sent": self.emcy_sent,
                "last_emcy": None if self.last_emcy is None else f"0x{self.last_emcy:04X}",
                "sdo_requests": self.sdo_requests, "rpdos": self.rpdos, "boots": self.boots,
                "consumer_heartbeat_timeouts": self.consumer_timeouts, "abort_connection_reactions": self.abort_reactions,
                "t_master_heartbeat": self.t_master_heartbeat, "t_consumer_timeout": self.t_consumer_timeout,
                "frames_rejected": dict(self.rejected)}


def _clamp16(v: int) -> int:
    return -32768 if v < -32768 else 32767 if v > 32767 else v


class _SendOnly(can.BusABC):
    """canopen's Network sends through the rig (SDO answers); the rig's loop does all receiving."""

    def __init__(self, rig):
        self.rig = rig
        self.channel_info = "virtual rig"
        super().__init__(channel=None)
        self._is_shutdown = True        # nothing of its own to close

    def send(self, msg, timeout=None):
        self.rig.send(msg.arbitration_id, bytes(msg.data))

    def _recv_internal(self, timeout):
        return None, False
