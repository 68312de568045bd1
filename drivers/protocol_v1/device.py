"""Protocol v1 as a device backend: DRIVE_CMD out; ENCODER, PSD_ANGLE and RIG_STATUS in.

Owns everything protocol-specific the loop must not know: identifiers, the rolling counters and
the DRIVE_CMD echo in ENCODER byte 5, status bits, and the counts -> rad conversion. Serves both
roles (drive and sway sensor). A frame that fails decoding is rejected and counted by the codec;
a replayed or out-of-sequence rig frame, or a DRIVE_CMD this node did not send, raises an alarm.
"""
from __future__ import annotations

import math

import can

from drivers.device import Device, DriveCommand, DriveState, Port, Reading, Sample, rad_per_count
from drivers.protocol_v1.codec import (Codec, DriveFlags, EncoderFrame, EncoderStatus, FaultCode, PsdFrame, PsdStatus,
                                       Reason, Rejection, RigState, RigStatusFrame, quantise_current)


def _flags(cmd: DriveCommand) -> int:
    f = 0
    if cmd.enable and not cmd.quick_stop:
        f |= DriveFlags.ENABLE
    if cmd.quick_stop:
        f |= DriveFlags.QUICK_STOP
    if cmd.fault_reset:
        f |= DriveFlags.FAULT_RESET
    return int(f)


def fault_text(code: int) -> str:
    return FaultCode(code).name if code in FaultCode._value2member_map_ else f"unknown fault code {code}"


class ProtocolV1Device(Device):
    name = "protocol_v1"

    def __init__(self, exp, port: Port, lockstep: bool = False):
        p = exp.protocol
        self.cfg, self.port = p, port
        self.codec = Codec(p, role="controller")
        self.rx_ids = frozenset({p.encoder_id, p.psd_angle_id, p.rig_status_id, p.drive_cmd_id})
        self.master_ids = frozenset({p.drive_cmd_id})
        self.rad_per_count = rad_per_count(exp.encoder.counts_per_rev, exp.encoder.gear_ratio)
        # in lockstep the rig sends one ENCODER per control period
        self._crank = Sample(period=exp.dt if lockstep else 1.0 / exp.encoder.rate_hz)
        self._sway = Sample(period=1.0 / exp.psd.rate_hz)
        self.encoder: EncoderFrame | None = None
        self.psd: PsdFrame | None = None
        self.status: RigStatusFrame | None = None
        self.foreign_drive_cmds = 0             # DRIVE_CMD frames on the bus this node did not send
        self.rejections: list[Rejection] = []   # the most recent few, for messages
        self._echo_t = math.nan

    # -- receive ------------------------------------------------------------------
    def handle(self, msg: can.Message, now: float) -> None:
        cid = msg.arbitration_id
        if cid == self.cfg.drive_cmd_id and not msg.is_extended_id:
            self.foreign_drive_cmds += 1        # own frames never come back (TappedBus drops echoes)
            return
        f = self.codec.decode(cid, msg.data, msg.is_extended_id, msg.is_remote_frame)
        t = type(f)
        if t is EncoderFrame:
            prev, self.encoder = self.encoder, f
            seq = self._crank.seq + (1 if prev is None else ((f.counter - prev.counter) & 0xFF or 1))
            self._crank.put(f.position_counts * self.rad_per_count, True, now, seq)
            if prev is None or f.echo != prev.echo:
                self._echo_t = msg.timestamp          # the first frame that shows a command applied
        elif t is PsdFrame:
            prev, self.psd = self.psd, f
            seq = self._sway.seq + (1 if prev is None else ((f.counter - prev.counter) & 0xFF or 1))
            self._sway.put(f.sway_angle, bool(f.status & PsdStatus.VALID), now, seq)
        elif t is RigStatusFrame:
            self.status = f
        elif t is Rejection:
            self.rejections = (self.rejections + [f])[-8:]

    def update(self, r: Reading, roles: frozenset[str], now: float) -> None:
        if "sway_sensor" in roles:
            r.sway_angle = self._sway
        if "drive" not in roles:
            return
        r.crank_angle = self._crank
        enc, st = self.encoder, self.status
        if enc is None:
            r.drive_state = DriveState.UNKNOWN
        elif enc.status & EncoderStatus.FAULT or (st is not None and st.state == RigState.FAULT):
            r.drive_state = DriveState.FAULT
            r.fault = (fault_text(st.fault_code) if st is not None and st.state == RigState.FAULT
                       else "fault code not reported yet")
        elif enc.status & EncoderStatus.DRIVE_ENABLED:
            r.drive_state = DriveState.ENABLED
        else:
            r.drive_state = DriveState.DISABLED
        if r.drive_state is not DriveState.FAULT:
            r.fault = None
        if st is not None:
            r.measured_current = st.measured_current
        if enc is not None:
            r.answered, r.answered_t = enc.echo, self._echo_t
        r.alarm = self._alarm()

    def _alarm(self) -> str | None:
        if self.foreign_drive_cmds:
            return (f"a second sender on DRIVE_CMD 0x{self.cfg.drive_cmd_id:03x}: {self.foreign_drive_cmds} "
                    "frame(s) this controller did not send (another controller or a spoofer on the bus)")
        rej = self.codec.stats.rejected
        if rej[Reason.STALE_COUNTER.value] or rej[Reason.OUT_OF_SEQUENCE.value]:
            last = next((x for x in reversed(self.rejections)
                         if x.reason in (Reason.STALE_COUNTER, Reason.OUT_OF_SEQUENCE)), None)
            what = f"0x{last.can_id:03x} {last.detail}" if last else "a rig frame"
            return f"rig frame out of sequence ({what}): a replayed frame, a second sender or a rig that restarted"
        if self.psd is not None and self.psd.status & PsdStatus.OUT_OF_RANGE:
            return "PSD camera reports the light spot out of range"
        return None

    # -- send ---------------------------------------------------------------------
    def command(self, cmd: DriveCommand, cycle: int) -> int:
        """One DRIVE_CMD; the token is its rolling counter (echoed back in ENCODER byte 5)."""
        if cmd.fault_reset:
            self.status = None           # the RIG_STATUS seen before the reset is stale now
        can_id, data = self.codec.encode_drive_cmd(cmd.current if cmd.enable and not cmd.quick_stop else 0.0,
                                                   _flags(cmd), cycle)
        self.port.send(can_id, data)
        return data[6]

    def forget_sequences(self) -> None:
        self.codec.forget_sequences()

    @classmethod
    def measurement_model(cls, exp) -> dict:
        rpc = rad_per_count(exp.encoder.counts_per_rev, exp.encoder.gear_ratio)
        return {"crank_angle": lambda q: math.floor(q / rpc + 0.5) * rpc,     # whole counts (ENCODER bytes 0-3)
                "current": quantise_current,                                  # whole mA (DRIVE_CMD bytes 0-1)
                "sway_angle": lambda th: th}                                  # the camera's urad pass unchanged

    def stats(self) -> dict:
        st = self.codec.stats
        return {"frames_accepted": st.accepted, "frames_rejected": dict(st.rejected), "frames_lost": st.lost,
                "frames_resynced": st.resyncs, "foreign_drive_cmds": self.foreign_drive_cmds}
