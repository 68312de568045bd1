"""The virtual rig's faces on the bus: which devices it emulates is what `[device]` names, so one
TOML file describes both ends (the controller's backends and the rig that plays them).

- `V1Node`: protocol v1 (DRIVE_CMD in; ENCODER, PSD_ANGLE, RIG_STATUS out).
- `Cia402Node`: a CiA 402 servo drive: object dictionary from the shipped EDS, SDO server and NMT
  slave (the `canopen` package's LocalNode), RPDO1/TPDO1 as the controller mapped them by SDO,
  the CiA 402 state machine (drivers/cia402/profile.py), heartbeat, EMCY on every fault.
- `DbcPsdNode`: a PSD camera sending the frames of the lab's DBC (counter and CRC filled in).

A node turns frames into calls on the rig's pure drive model and the rig's state into frames;
nothing physical is computed here. Stop commands apply on receipt; with [device.sync] other drive
commands apply on the next SYNC (CiA 402 synchronous RPDO), where the nodes also sample.
"""
from __future__ import annotations

import math
import struct

import can

from drivers.cia402 import profile as p402
from drivers.cia402.device import _RPDO, _TPDO, NMT_OPERATIONAL, eds_path
from drivers.cia402.profile import Cw, State
from drivers.dbc_sensor import load_map
from drivers.protocol_v1.codec import Codec, DriveCmd, DriveFlags, FaultCode, PsdStatus, RigState, frame_crc
from virtual_rig.sensors import encoder_counts


class RigNode:
    drive = False                      # commands the drive model (one node per rig does)
    rx_ids: frozenset[int] = frozenset()

    def on_frame(self, msg: can.Message, now: float) -> bool:
        """Returns True when a drive command was applied now (lockstep's step trigger without SYNC)."""
        return False

    def on_sync(self, now: float) -> None:
        """Apply the command received since the last SYNC (drive nodes)."""

    def publish(self, psd_sample, on_sync: bool) -> None:
        """Send measurements: after a lockstep step, each real-time tick, or on SYNC."""

    def handshake(self) -> None:
        """Lockstep, before the first command: the first measurement, again until answered."""

    def periodic(self, now: float) -> None:
        """Status and heartbeat on their own timers."""

    def status_if_changed(self) -> None:
        pass

    def stats(self) -> dict:
        return {}


class V1Node(RigNode):
    drive = True

    def __init__(self, rig, sends_psd: bool, sends_drive: bool = True):
        self.rig, self.psd_on, self.drive = rig, sends_psd, sends_drive
        p = rig.exp.protocol
        self.codec = Codec(p, role="rig")
        self.rx_ids = frozenset({p.drive_cmd_id}) if sends_drive else frozenset()
        self._status_sent: tuple | None = None
        self._next_status = 0.0
        self._pending: DriveCmd | None = None
        self._pending_t = 0.0

    def on_frame(self, msg, now) -> bool:
        rig, drive = self.rig, self.rig.drive
        breaks = self.codec.stats.sequence_breaks
        f = self.codec.decode(msg.arbitration_id, msg.data, msg.is_extended_id, msg.is_remote_frame)
        enabled = drive.state == RigState.ENABLED
        applied = False
        if isinstance(f, DriveCmd):
            rig.last_flags = f.flags
            stop = bool(f.flags & DriveFlags.QUICK_STOP) or not f.flags & DriveFlags.ENABLE
            if rig.sync_on and not stop:
                self._pending, self._pending_t = f, now        # applied on the next SYNC
                drive.last_cmd_time = now                     # the watchdog sees a live sender
            else:
                rig.apply(lambda: drive.on_command(f.current_cmd, f.flags, f.counter, now))   # a stop applies at once
                applied = True
        if enabled and self.codec.stats.sequence_breaks != breaks:
            drive.fault(FaultCode.COUNTER_CONFLICT)   # two senders on DRIVE_CMD: latched
        return applied

    def on_sync(self, now) -> None:
        f, self._pending = self._pending, None
        if f is not None:
            self.rig.apply(lambda: self.rig.drive.on_command(f.current_cmd, f.flags, f.counter, now))

    def publish(self, psd_sample, on_sync) -> None:
        rig = self.rig
        if self.psd_on and psd_sample is not None:
            status = (PsdStatus.VALID if psd_sample.valid else 0) | (PsdStatus.OUT_OF_RANGE if psd_sample.out_of_range else 0)
            rig.send(*self.codec.encode_psd(psd_sample.angle_urad, int(status)))
        if self.drive:
            rig.send(*self.codec.encode_encoder(encoder_counts(rig.exp.encoder, rig.plant.state.q),
                                                rig.drive.encoder_status, rig.drive.echo))
            rig.encoder_frames += 1

    def handshake(self) -> None:
        self.publish(self.rig.camera.latest, False)
        self._send_status()

    def periodic(self, now) -> None:
        if now >= self._next_status:
            self._send_status()
            self._next_status = now + self.rig.run_cfg.status_period_s

    def status_if_changed(self) -> None:
        d = self.rig.drive
        if self.drive and (d.state, d.fault_code) != self._status_sent:
            self._send_status()

    def _send_status(self) -> None:
        if not self.drive:
            return
        d = self.rig.drive
        self._status_sent = (d.state, d.fault_code)
        self.rig.send(*self.codec.encode_rig_status(int(d.state), int(d.fault_code), d.current,
                                                    self.codec.stats.rejected_total))

    def stats(self) -> dict:
        s = self.codec.stats
        return {"frames_accepted": s.accepted, "frames_rejected": dict(s.rejected), "frames_lost": s.lost,
                "frames_ignored": s.ignored, "frames_resynced": s.resyncs, "stops_out_of_turn": s.stops_out_of_turn}


# FaultCode of the drive model -> the EMCY error code the emulated CiA 402 drive sends
EMCY_OF = {FaultCode.WATCHDOG: 0x8250, FaultCode.TRAVEL_END_STOP: 0xFF01, FaultCode.INJECTED: 0xFF02,
           FaultCode.COUNTER_CONFLICT: 0x8250}


class Cia402Node(RigNode):
    """The emulated CiA 402 drive. The drive model (virtual_rig/drive.py) is its power stage; this
    node keeps the CiA 402 state and maps it: OPERATION ENABLED = the model ENABLED, QUICK STOP
    ACTIVE = the model's quick-stop ramp, any model fault = FAULT + EMCY."""
    drive = True

    def __init__(self, rig):
        import canopen
        self.rig = rig
        c = self.c = rig.exp.device.cia402
        n = c.node_id
        self.node = canopen.LocalNode(n, canopen.import_od(str(eds_path(c)), n))
        self.node._write_callbacks.remove(self.node.nmt.on_write)   # the rig sends heartbeats on its own clock
        self.net = canopen.Network(_SendOnly(rig))
        self.net.add_node(self.node)
        self.node.nmt.state = "PRE-OPERATIONAL"
        self.node.add_read_callback(self._on_read)
        self.rx_ids = frozenset({0x600 + n, 0x000, 0x200 + n})
        self.state = State.SWITCH_ON_DISABLED
        self._cw = 0
        self._pending: tuple[int, int] | None = None   # (controlword, target torque) received since the last SYNC
        self._next_hb = 0.0
        self._fault_sent: FaultCode | None = None
        self.emcy_sent = 0
        self.sdo_requests = 0
        self.rpdos = 0
        self._hb_booted = False

    # the controller's SDO writes land in the node's data store; read what it mapped from there
    def _u(self, index: int, sub: int = 0) -> int:
        return int.from_bytes(self.node.get_data(index, sub), "little")

    def _on_read(self, index: int, subindex: int, od):
        """Live objects an SDO upload reads from the drive's state, not from the data store."""
        if index == p402.MODES_DISPLAY:
            return int.from_bytes(self.node.get_data(p402.MODES_OF_OPERATION, 0), "little", signed=True)
        if index == p402.STATUSWORD_IDX:
            return p402.STATUSWORD[self.state]
        return None

    @property
    def operational(self) -> bool:
        return self.node.nmt.state == "OPERATIONAL"

    def on_frame(self, msg, now) -> bool:
        cid = msg.arbitration_id
        if cid == 0x000:
            before = self.node.nmt.state
            self.net.notify(cid, msg.data, msg.timestamp)     # NMT command -> the node's NmtSlave
            if self.node.nmt.state != before:
                self._next_hb = 0.0                           # heartbeat at once on a state change
            return False
        if cid == 0x600 + self.c.node_id:
            self.sdo_requests += 1
            self.net.notify(cid, msg.data, msg.timestamp)     # SDO server answers through _SendOnly
            return False
        if not self.operational or len(msg.data) != _RPDO.size or self._u(0x1400, 1) & 0x80000000:
            return False                                       # PDOs only when operational and mapped
        cw, torque = _RPDO.unpack_from(msg.data)
        self.rpdos += 1
        self.rig.drive.last_cmd_time = now                     # the watchdog sees a live master
        if p402.command_of(cw) in (Cw.QUICK_STOP, Cw.DISABLE_VOLTAGE) or not self.rig.sync_on:
            self._apply(cw, torque, now)                       # a stop applies at once
            return True
        self._pending = (cw, torque)
        return False

    def on_sync(self, now) -> None:
        p, self._pending = self._pending, None
        if p is not None:
            self._apply(*p, now)

    def _apply(self, cw: int, torque: int, now: float) -> None:
        rig, d = self.rig, self.rig.drive
        prev = self.state
        self.state = p402.next_state(self.state, cw, self._cw)
        self._cw = cw
        rated = self._u(p402.MOTOR_RATED_CURRENT) / 1000.0         # [A] (mA in the object dictionary)
        # torque modes 4 and 10 alike: the power stage follows the target torque as a current
        current = p402.current_of_permille(self.c.current_sign * torque, rated)
        if self.state is State.OPERATION_ENABLED:
            flags = int(DriveFlags.ENABLE)
        elif self.state is State.QUICK_STOP_ACTIVE:
            flags, current = int(DriveFlags.QUICK_STOP), 0.0
        elif prev in (State.FAULT,) and self.state is State.SWITCH_ON_DISABLED:
            flags, current = int(DriveFlags.FAULT_RESET), 0.0
            self._fault_sent = None
        else:
            flags, current = 0, 0.0
        lim = self._u(p402.MAX_TORQUE) * rated / 1000.0          # the drive clamps at its max torque
        current = max(-lim, min(lim, current))
        rig.last_flags = flags
        rig.apply(lambda: d.on_command(current, flags, 0, now))

    def _sync_model_fault(self) -> None:
        """A fault of the power stage (watchdog, end stop, injected) is a CiA 402 FAULT with its EMCY."""
        d = self.rig.drive
        if d.state == RigState.FAULT and self.state is not State.FAULT:
            self.state = State.FAULT
        if d.state == RigState.FAULT and self._fault_sent != d.fault_code:
            self._fault_sent = d.fault_code
            code = EMCY_OF.get(FaultCode(d.fault_code), 0x1000)
            self.rig.send(0x80 + self.c.node_id, struct.pack("<HB5s", code, 0x01, b"\0" * 5))
            self.emcy_sent += 1
        if self.state is State.QUICK_STOP_ACTIVE and d.brake:
            self.state = State.SWITCH_ON_DISABLED              # quick stop option 2: stopped -> switch on disabled

    def publish(self, psd_sample, on_sync) -> None:
        self._sync_model_fault()
        if not on_sync or not self.operational or self._u(0x1800, 1) & 0x80000000:
            return                                              # TPDO1 answers SYNC only (transmission type 1)
        c, rig = self.c, self.rig
        rpi = 2.0 * math.pi / c.counts_per_crank_rev                # the expression the backend's model uses
        pos = c.position_offset + c.position_sign * math.floor(rig.plant.state.q / rpi + 0.5)
        sw = p402.STATUSWORD[self.state] | p402.SW_REMOTE | (p402.SW_VOLTAGE_ENABLED if self.state in (
            State.SWITCHED_ON, State.OPERATION_ENABLED, State.QUICK_STOP_ACTIVE) else 0)
        cur = p402.torque_permille(rig.drive.current * c.current_sign, self._u(p402.MOTOR_RATED_CURRENT) / 1000.0)
        rig.send(self._u(0x1800, 1) & 0x7FF, _TPDO.pack(sw, pos - (1 << 32) if pos >= 1 << 31 else pos, cur))
        rig.encoder_frames += 1

    def periodic(self, now) -> None:
        self._sync_model_fault()
        period = self._u(p402.HEARTBEAT_TIME) / 1000.0
        if not self._hb_booted:
            self._hb_booted = True
            self.rig.send(0x700 + self.c.node_id, b"\x00")          # boot-up
        if period > 0 and now >= self._next_hb and not self.rig.heartbeat_lost:
            code = {"PRE-OPERATIONAL": 0x7F, "OPERATIONAL": NMT_OPERATIONAL, "STOPPED": 0x04}.get(self.node.nmt.state, 0x7F)
            self.rig.send(0x700 + self.c.node_id, bytes((code,)))
            self._next_hb = now + period

    def stats(self) -> dict:
        return {"cia402_state": self.state.value, "nmt_state": self.node.nmt.state, "emcy_sent": self.emcy_sent,
                "sdo_requests": self.sdo_requests, "rpdos": self.rpdos}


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


class DbcPsdNode(RigNode):
    """A PSD camera sending the lab DBC's frames: page 0 (the angle) per camera sample, page 1
    (diagnostics) every 100 ms when the message is multiplexed."""

    def __init__(self, rig):
        self.rig = rig
        cfg = rig.exp.device.dbc
        self.map = load_map(cfg, rig.exp.sway_limit_deg)
        self.counter = 0
        self.frames = 0
        self._next_diag = 0.0

    def publish(self, psd_sample, on_sync) -> None:
        if psd_sample is None:
            return
        m = self.map
        buf = bytearray(m.dlc)
        theta = psd_sample.angle_urad * 1e-6
        m.angle.put_raw(buf, m.angle.raw_of(m.offset + m.sign * theta / m.rad_per_unit))
        if m.mux is not None:
            m.mux.put_raw(buf, m.mux_ids[0])
        if m.valid is not None:
            ok = psd_sample.valid and not psd_sample.out_of_range
            m.valid.put_raw(buf, m.valid_value if ok else (0 if m.valid_value else 1))
        if m.counter is not None:
            m.counter.put_raw(buf, self.counter)
            self.counter = (self.counter + 1) % (1 << m.counter.length)
        if m.crc is not None:
            at = m.dlc - 1 - m.crc.shift // 8 if m.crc.big_endian else m.crc.shift // 8
            buf[at] = frame_crc(m.can_id, bytes(buf[:at] + buf[at + 1:]))
        self.rig.send(m.can_id, bytes(buf), m.extended)
        self.frames += 1

    def handshake(self) -> None:
        self.publish(self.rig.camera.latest, False)

    def periodic(self, now) -> None:
        m = self.map
        if m.mux is None or now < self._next_diag:
            return
        self._next_diag = now + 0.1
        buf = bytearray(m.dlc)
        m.mux.put_raw(buf, 1)                                  # a diagnostics page the controller skips
        self.rig.send(m.can_id, bytes(buf), m.extended)

    def stats(self) -> dict:
        return {"psd_frames": self.frames}


def make_nodes(rig) -> list[RigNode]:
    """The nodes `[device]` names, sensors first (in lockstep the drive's answer comes last)."""
    cfg = rig.exp.device
    nodes: list[RigNode] = []
    if cfg.sway_sensor == "dbc":
        nodes.append(DbcPsdNode(rig))
    if cfg.drive == "cia402":
        nodes.append(Cia402Node(rig))
        if cfg.sway_sensor == "protocol_v1":
            nodes.insert(0, V1Node(rig, sends_psd=True, sends_drive=False))
    else:
        nodes.append(V1Node(rig, sends_psd=cfg.sway_sensor == "protocol_v1"))
    return nodes

