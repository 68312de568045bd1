"""CAN protocol v1: the four frames, rolling counter and CRC-8/SAE-J1850 (docs/protocol.md, drivers/crane.dbc).

Classic CAN 2.0A, DLC 8, little-endian. Byte 6 = rolling counter per identifier,
byte 7 = CRC-8 (poly 0x1D, init 0xFF, final XOR 0xFF) over the identifier as two
bytes little-endian followed by bytes 0..6.

`Codec.decode` never raises: a bad frame comes back as a `Rejection` with its
reason, and the per-reason count goes up. Values are in SI units
(A, rad); the wire carries mA, counts and urad.
"""
from __future__ import annotations

import enum
import struct
from dataclasses import dataclass, field

from controller.errors import require

# --- CRC-8/SAE-J1850 ----------------------------------------------------------


def _crc_table() -> bytes:
    table = bytearray(256)
    for b in range(256):
        c = b
        for _ in range(8):
            c = ((c << 1) ^ 0x1D) & 0xFF if c & 0x80 else (c << 1) & 0xFF
        table[b] = c
    return bytes(table)


CRC_TABLE = _crc_table()


def crc8(data: bytes, init: int = 0xFF) -> int:
    """CRC-8/SAE-J1850 of `data` (check value 0x4B for b'123456789')."""
    c = init
    t = CRC_TABLE
    for b in data:
        c = t[c ^ b]
    return c ^ 0xFF


def frame_crc(can_id: int, payload7: bytes) -> int:
    """CRC over the identifier (two bytes, little-endian) then bytes 0..6."""
    t = CRC_TABLE
    c = t[0xFF ^ (can_id & 0xFF)]
    c = t[c ^ ((can_id >> 8) & 0xFF)]
    for b in payload7:
        c = t[c ^ b]
    return c ^ 0xFF


# --- frames -------------------------------------------------------------------

class DriveFlags(enum.IntFlag):
    ENABLE = 0x01
    FAULT_RESET = 0x02
    QUICK_STOP = 0x04


class EncoderStatus(enum.IntFlag):
    DRIVE_ENABLED = 0x01
    FAULT = 0x02
    WATCHDOG_TRIPPED = 0x04
    CURRENT_LIMITED = 0x08
    TRAVEL_LIMIT = 0x10


class PsdStatus(enum.IntFlag):
    VALID = 0x01
    OUT_OF_RANGE = 0x02


class RigState(enum.IntEnum):
    BOOT = 0
    DISABLED = 1
    ENABLED = 2
    FAULT = 3


class FaultCode(enum.IntEnum):
    NONE = 0
    WATCHDOG = 1          # no valid DRIVE_CMD for watchdog_ms while enabled
    INJECTED = 2          # fault injected by the operator or a test (hil rig --inject-fault-at)
    TRAVEL_END_STOP = 3   # the trolley hit an end stop while enabled
    COUNTER_CONFLICT = 4  # while enabled, a DRIVE_CMD repeated or jumped the rolling counter: a second sender


@dataclass(frozen=True, slots=True)
class DriveCmd:
    current_cmd: float     # [A]
    flags: int             # DriveFlags
    cycle: int             # controller cycle number, low 16 bits
    counter: int = 0


@dataclass(frozen=True, slots=True)
class EncoderFrame:
    position_counts: int   # motor shaft, absolute
    status: int            # EncoderStatus
    echo: int              # counter of the last valid DRIVE_CMD applied
    counter: int = 0


@dataclass(frozen=True, slots=True)
class PsdFrame:
    sway_angle: float      # [rad]
    status: int            # PsdStatus
    counter: int = 0


@dataclass(frozen=True, slots=True)
class RigStatusFrame:
    state: int             # RigState
    fault_code: int        # FaultCode
    measured_current: float  # [A]
    rejected_frames: int
    counter: int = 0


class Reason(str, enum.Enum):
    WRONG_LENGTH = "wrong_length"
    BAD_CRC = "bad_crc"
    STALE_COUNTER = "stale_counter"
    OUT_OF_RANGE = "out_of_range"
    WRONG_FORMAT = "wrong_format"   # extended id, remote or error frame on a protocol id
    OUT_OF_SEQUENCE = "out_of_sequence"  # counter jumped back or far ahead: a replay, a second sender, a restart


@dataclass(frozen=True, slots=True)
class Rejection:
    can_id: int
    reason: Reason
    detail: str = ""


@dataclass(frozen=True)
class ProtocolConfig:
    drive_cmd_id: int = 0x110
    encoder_id: int = 0x120
    psd_angle_id: int = 0x121
    rig_status_id: int = 0x130

    def __post_init__(self) -> None:
        ids = (self.drive_cmd_id, self.encoder_id, self.psd_angle_id, self.rig_status_id)
        for name, v in zip(("drive_cmd_id", "encoder_id", "psd_angle_id", "rig_status_id"), ids):
            require(isinstance(v, int) and 0 <= v <= 0x7FF, name, v, "must be an 11-bit identifier (0..0x7FF)")
        require(len(set(ids)) == 4, "protocol ids", ids, "must be four different identifiers")


_DRIVE = struct.Struct("<hBBH")   # current [mA], flags, reserved, cycle
_ENC = struct.Struct("<iBB")      # position [counts], status, echo
_PSD = struct.Struct("<iBB")      # angle [urad], status, reserved
_STATUS = struct.Struct("<BBhH")  # state, fault code, measured current [mA], rejected frames


def _mA(current: float) -> int:
    v = round(current * 1000.0)
    return -32768 if v < -32768 else 32767 if v > 32767 else v


def quantise_current(current: float) -> float:
    """The current the rig receives for a command of `current` [A]: whole mA in int16 (DRIVE_CMD bytes 0-1)."""
    return _mA(current) * 0.001


@dataclass
class LinkStats:
    """What one receiver has seen: accepted frames, lost frames (counter gaps), rejections by reason."""

    accepted: int = 0
    lost: int = 0
    ignored: int = 0                                   # frames with ids that are not ours
    resyncs: int = 0                                   # counter sequences restarted (MAX_GAP rule)
    stops_out_of_turn: int = 0                         # stop commands honoured despite a stale/out-of-sequence counter
    sequence_breaks: int = 0                           # frames whose counter step was not 1..MAX_GAP (any outcome)
    rejected: dict[str, int] = field(default_factory=lambda: {r.value: 0 for r in Reason})

    @property
    def rejected_total(self) -> int:
        return sum(self.rejected.values())


# A counter step above this is not frame loss but a replay, a second sender or a restarted node.
# 100 frames is 0.1 s at 1 kHz, beyond any sensor timeout: a real gap that long is caught as silence
# first. A replay older than 255 - MAX_GAP frames passes as "loss", but the next genuine frame then
# steps back and is rejected, so the replay is still seen.
MAX_GAP = 100
RESYNC_AFTER = 3   # consecutive in-sequence frames of a new sequence before it is followed


def is_stop(cmd: "DriveCmd") -> bool:
    """QUICK_STOP or a command without ENABLE: honoured whatever its counter (only its CRC must hold)."""
    return bool(cmd.flags & DriveFlags.QUICK_STOP) or not cmd.flags & DriveFlags.ENABLE


class Codec:
    """Encoder/decoder for one node: a transmit counter and a receive tracker per identifier.

    Receive rule per identifier: counter step 1..MAX_GAP accepted (step - 1 frames counted lost);
    step 0 rejected STALE_COUNTER; a larger step rejected OUT_OF_SEQUENCE, until RESYNC_AFTER
    frames in a row continue the new sequence (a restarted node), which is then followed
    (stats.resyncs). A DRIVE_CMD that stops the drive is accepted whatever its counter.
    """

    def __init__(self, cfg: ProtocolConfig = ProtocolConfig(), role: str | None = None):
        """role "rig" decodes only DRIVE_CMD, "controller" only the rig's frames (a node's own frames,
        looped back by udp_multicast, are then ignored); None decodes all four."""
        self.cfg = cfg
        self._tx = {}
        self._rx_last: dict[int, int] = {}
        self._new_seq: dict[int, tuple[int, int]] = {}   # id -> (last counter, run length) of a new sequence
        self.stats = LinkStats()
        self._decoders = {cfg.drive_cmd_id: self._dec_drive, cfg.encoder_id: self._dec_encoder,
                          cfg.psd_angle_id: self._dec_psd, cfg.rig_status_id: self._dec_status}
        if role == "rig":
            self._decoders = {cfg.drive_cmd_id: self._dec_drive}
        elif role == "controller":
            del self._decoders[cfg.drive_cmd_id]
        elif role is not None:
            raise ValueError(f"role = {role!r}: expected 'rig', 'controller' or None")

    def forget_sequences(self) -> None:
        """Start following every identifier's counter afresh (after frames were knowingly skipped)."""
        self._rx_last.clear()
        self._new_seq.clear()

    # -- encoding ------------------------------------------------------------
    def _seal(self, can_id: int, body6: bytes) -> bytes:
        n = self._tx.get(can_id, 0)
        self._tx[can_id] = (n + 1) & 0xFF
        head = body6 + bytes((n,))
        return head + bytes((frame_crc(can_id, head),))

    def encode_drive_cmd(self, current_cmd: float, flags: int, cycle: int) -> tuple[int, bytes]:
        return self.cfg.drive_cmd_id, self._seal(self.cfg.drive_cmd_id,
                                                 _DRIVE.pack(_mA(current_cmd), flags & 0x07, 0, cycle & 0xFFFF))

    def encode_encoder(self, position_counts: int, status: int, echo: int) -> tuple[int, bytes]:
        return self.cfg.encoder_id, self._seal(self.cfg.encoder_id, _ENC.pack(position_counts, status & 0x1F, echo & 0xFF))

    def encode_psd(self, angle_urad: int, status: int) -> tuple[int, bytes]:
        return self.cfg.psd_angle_id, self._seal(self.cfg.psd_angle_id, _PSD.pack(angle_urad, status & 0x03, 0))

    def encode_rig_status(self, state: int, fault_code: int, measured_current: float,
                          rejected_frames: int) -> tuple[int, bytes]:
        return self.cfg.rig_status_id, self._seal(self.cfg.rig_status_id,
                                                  _STATUS.pack(state, fault_code, _mA(measured_current),
                                                               min(rejected_frames, 0xFFFF)))

    # -- decoding ------------------------------------------------------------
    def decode(self, can_id: int, data: bytes, is_extended: bool = False, is_remote: bool = False):
        """A frame dataclass, a Rejection, or None for an identifier that is not part of the protocol."""
        dec = self._decoders.get(can_id)
        if dec is None:
            self.stats.ignored += 1
            return None
        if is_extended or is_remote:
            return self._reject(can_id, Reason.WRONG_FORMAT, "extended or remote frame")
        if len(data) != 8:
            return self._reject(can_id, Reason.WRONG_LENGTH, f"DLC {len(data)}, expected 8")
        data = bytes(data)
        if frame_crc(can_id, data[:7]) != data[7]:
            return self._reject(can_id, Reason.BAD_CRC, f"crc 0x{data[7]:02x}")
        counter = data[6]
        frame = dec(data, counter)
        if isinstance(frame, Rejection):
            return frame
        last = self._rx_last.get(can_id)
        step = None if last is None else (counter - last) & 0xFF
        if step is not None and not 1 <= step <= MAX_GAP:
            self.stats.sequence_breaks += 1
            if type(frame) is DriveCmd and is_stop(frame):
                self.stats.stops_out_of_turn += 1      # a stop always wins
            elif step == 0:
                return self._reject(can_id, Reason.STALE_COUNTER, f"counter {counter} repeated")
            else:
                prev = self._new_seq.get(can_id)
                run = prev[1] + 1 if prev is not None and (counter - prev[0]) & 0xFF == 1 else 1
                self._new_seq[can_id] = (counter, run)
                if run < RESYNC_AFTER:
                    return self._reject(can_id, Reason.OUT_OF_SEQUENCE, f"counter {counter} after {last}")
                self.stats.resyncs += 1
            step = 1
        self._new_seq.pop(can_id, None)
        if step is not None:
            self.stats.lost += step - 1
        self._rx_last[can_id] = counter
        self.stats.accepted += 1
        return frame

    def _reject(self, can_id: int, reason: Reason, detail: str) -> Rejection:
        self.stats.rejected[reason.value] += 1
        return Rejection(can_id, reason, detail)

    def _dec_drive(self, data: bytes, counter: int):
        ma, flags, reserved, cycle = _DRIVE.unpack_from(data)
        if flags & ~0x07 or reserved:
            return self._reject(self.cfg.drive_cmd_id, Reason.OUT_OF_RANGE, f"flags 0x{flags:02x} reserved {reserved}")
        return DriveCmd(ma * 0.001, flags, cycle, counter)  # same expression as quantise_current

    def _dec_encoder(self, data: bytes, counter: int):
        counts, status, echo = _ENC.unpack_from(data)
        if status & ~0x1F:
            return self._reject(self.cfg.encoder_id, Reason.OUT_OF_RANGE, f"status 0x{status:02x}")
        return EncoderFrame(counts, status, echo, counter)

    def _dec_psd(self, data: bytes, counter: int):
        urad, status, reserved = _PSD.unpack_from(data)
        if status & ~0x03 or reserved or abs(urad) > 3_141_593:
            return self._reject(self.cfg.psd_angle_id, Reason.OUT_OF_RANGE, f"angle {urad} urad status 0x{status:02x}")
        return PsdFrame(urad * 1e-6, status, counter)

    def _dec_status(self, data: bytes, counter: int):
        state, fault, ma, rejected = _STATUS.unpack_from(data)
        if state > RigState.FAULT:
            return self._reject(self.cfg.rig_status_id, Reason.OUT_OF_RANGE, f"state {state}")
        return RigStatusFrame(state, fault, ma * 0.001, rejected, counter)
