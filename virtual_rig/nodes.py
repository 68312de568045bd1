"""The virtual rig's faces on the bus: which devices it emulates is what `[device]` names, so one
TOML file describes both ends (the controller's backends and the rig that plays them).

- `V1Node`: protocol v1 (DRIVE_CMD in; ENCODER, PSD_ANGLE, RIG_STATUS out).
- `Cia402Node` (virtual_rig/cia402_node.py): a strict CiA 402 servo drive, from the EDS
  [device.cia402] names.
- `DbcPsdNode`: a PSD camera sending the frames of the lab's DBC (counter and CRC filled in).

A node turns frames into calls on the rig's pure drive model and the rig's state into frames;
nothing physical is computed here. Protocol v1: stop commands apply on receipt; with [device.sync]
other drive commands apply on the next SYNC, where the nodes also sample.
"""
from __future__ import annotations


import can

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

    def advanced(self, t: float, psd_sample) -> None:
        """Real time with SYNC: the plant and the camera have been advanced to monotonic time `t`;
        `psd_sample`: the camera's sample that became available meanwhile, else None (a sensor on
        its own clock sends it)."""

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


class DbcPsdNode(RigNode):
    """A PSD camera sending the lab DBC's frames: page 0 (the angle) per camera sample, page 1
    (diagnostics) every 100 ms when the message is multiplexed. Sampled as the DBC declares it
    ([device.dbc] sampling): on SYNC, or on its own clock at rate_hz, whatever SYNC does (lockstep:
    one frame per step either way, so runs stay deterministic)."""

    def __init__(self, rig):
        self.rig = rig
        cfg = rig.exp.device.dbc
        self.map = load_map(cfg, rig.exp.sway_limit_deg)
        self.own_clock = rig.sync_on and not self.map.on_sync and not rig.run_cfg.lockstep
        self.period = 1.0 / cfg.rate_hz
        self.counter = 0
        self.frames = 0
        self._next_diag = 0.0
        self._next_frame = 0.0

    def publish(self, psd_sample, on_sync) -> None:
        if psd_sample is None or (on_sync and self.own_clock):
            return
        self._send(psd_sample)

    def _send(self, psd_sample) -> None:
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

    def advanced(self, t, psd_sample) -> None:
        # one frame per camera sample once the plant runs (the rig advances it one period at a time
        # after a stall, so a rig that fell behind sends the samples late, in order, each with its own
        # period's motion, as a real camera's queued frames arrive); at rest before the first ENABLE,
        # the latest sample on the wall clock
        if not self.own_clock:
            return
        if self.rig.t_enable is not None:
            if psd_sample is not None:
                self._send(psd_sample)
        elif t >= self._next_frame and self.rig.camera.latest is not None:
            self._next_frame += self.period
            if self._next_frame < t:
                self._next_frame = t + self.period         # after a stall: on, without a burst
            self._send(self.rig.camera.latest)

    def periodic(self, now) -> None:
        m = self.map
        if m.mux is None or now < self._next_diag:
            return
        self._next_diag = now + 0.1
        buf = bytearray(m.dlc)
        m.mux.put_raw(buf, 1)                                  # a diagnostics page the controller skips
        self.rig.send(m.can_id, bytes(buf), m.extended)

    def stats(self) -> dict:
        return {"psd_frames": self.frames, "sampling": "own clock" if self.own_clock else "per step / SYNC"}


def make_nodes(rig) -> list[RigNode]:
    """The nodes `[device]` names, sensors first (in lockstep the drive's answer comes last)."""
    cfg = rig.exp.device
    nodes: list[RigNode] = []
    if cfg.sway_sensor == "dbc":
        nodes.append(DbcPsdNode(rig))
    if cfg.drive == "cia402":
        from virtual_rig.cia402_node import Cia402Node      # canopen only where a CiA 402 drive is played
        nodes.append(Cia402Node(rig))
        if cfg.sway_sensor == "protocol_v1":
            nodes.insert(0, V1Node(rig, sends_psd=True, sends_drive=False))
    else:
        nodes.append(V1Node(rig, sends_psd=cfg.sway_sensor == "protocol_v1"))
    return nodes

