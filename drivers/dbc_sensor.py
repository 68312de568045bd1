"""The sway angle from a message of the user's DBC file ([device.dbc], docs/deployment.md).

The DBC is loaded with cantools once, at construction; each signal used is compiled into a
`Field` (shift, mask, sign, factor, offset), so the per-frame path is a few integer operations
(tests/drivers/test_dbc_sensor.py proves it equal to cantools' decode). Multiplexed messages are
followed: a frame of another multiplexer page is skipped, not rejected. Optional rolling counter
and CRC-8/SAE-J1850 (protocol v1's rule, over the identifier and the frame without its CRC byte)
are checked like protocol v1's. Every misconfiguration is a ConfigError naming the field.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import can

from controller.errors import ConfigError
from drivers.device import Device, Port, Reading, Sample
from drivers.protocol_v1.codec import MAX_GAP, RESYNC_AFTER, frame_crc

# the physical unit of the angle signal -> radians per unit
UNIT_RAD = {"deg": math.pi / 180.0, "rad": 1.0, "mrad": 1e-3, "urad": 1e-6}


@dataclass(frozen=True)
class Field:
    """One DBC signal, compiled: raw = (int(data) >> shift) & mask (big- or little-endian integer)."""
    name: str
    big_endian: bool
    shift: int
    length: int
    signed: bool
    scale: float
    offset: float
    minimum: float | None
    maximum: float | None

    def raw(self, data: bytes) -> int:
        v = int.from_bytes(data, "big" if self.big_endian else "little") >> self.shift
        v &= (1 << self.length) - 1
        if self.signed and v >> (self.length - 1):
            v -= 1 << self.length
        return v

    def value(self, data: bytes) -> float:
        return self.raw(data) * self.scale + self.offset

    def put_raw(self, buf: bytearray, raw: int) -> None:
        """Write `raw` into `buf` (the emulated node encodes with this; tests check it against cantools)."""
        n = len(buf)
        order = "big" if self.big_endian else "little"
        whole = int.from_bytes(buf, order)
        mask = ((1 << self.length) - 1) << self.shift
        whole = (whole & ~mask) | ((raw & ((1 << self.length) - 1)) << self.shift)
        buf[:] = whole.to_bytes(n, order)

    def raw_of(self, value: float) -> int:
        """The raw value nearest `value`, clamped to the signal's integer range."""
        r = round((value - self.offset) / self.scale)
        lo, hi = (-(1 << (self.length - 1)), (1 << (self.length - 1)) - 1) if self.signed else (0, (1 << self.length) - 1)
        return lo if r < lo else hi if r > hi else r

    @property
    def value_range(self) -> tuple[float, float]:
        lo, hi = (-(1 << (self.length - 1)), (1 << (self.length - 1)) - 1) if self.signed else (0, (1 << self.length) - 1)
        a, b = lo * self.scale + self.offset, hi * self.scale + self.offset
        return (min(a, b), max(a, b))


def compile_signal(sig, dlc: int, where: str) -> Field:
    if sig.is_float:
        raise ConfigError(f"{where} = {sig.name!r}: a float signal; only integer signals are supported")
    if sig.byte_order == "little_endian":
        big, shift = False, sig.start
    else:   # Motorola: cantools' start is the MSB in the DBC's sawtooth numbering
        msb = (sig.start // 8) * 8 + (7 - sig.start % 8)          # bit index from the frame's first bit
        shift = dlc * 8 - (msb + sig.length)
        big = True
    if shift < 0 or shift + sig.length > dlc * 8:
        raise ConfigError(f"{where} = {sig.name!r}: does not fit in the message's {dlc} bytes")
    return Field(sig.name, big, shift, sig.length, sig.is_signed, float(sig.scale), float(sig.offset),
                 sig.minimum, sig.maximum)


@dataclass(frozen=True)
class DbcMap:
    """What the backend and the emulated node share: the message and its compiled fields."""
    can_id: int
    extended: bool
    dlc: int
    angle: Field
    valid: Field | None
    counter: Field | None
    crc: Field | None
    mux: Field | None                  # the multiplexer, when the angle signal is multiplexed
    mux_ids: tuple[int, ...]
    rad_per_unit: float
    sign: int
    offset: float                      # [unit] at sway_angle 0
    valid_value: int
    on_sync: bool = False              # sampled on SYNC (else on the sensor's own clock)

    def sway_of(self, data: bytes) -> float:
        """sway_angle [rad] of a frame (the fast path)."""
        return self.sign * (self.angle.value(data) - self.offset) * self.rad_per_unit

    def quantise(self, theta: float) -> float:
        """sway_angle [rad] as the frame can carry `theta` [rad] (the same arithmetic as a real round trip)."""
        buf = bytearray(self.dlc)
        self.angle.put_raw(buf, self.angle.raw_of(self.offset + self.sign * theta / self.rad_per_unit))
        return self.sway_of(bytes(buf))


def resolve_path(file: str, base: Path | None) -> Path:
    p = Path(file).expanduser()
    return p if p.is_absolute() or base is None else base / p


def load_map(cfg, sway_limit_deg: float) -> DbcMap:
    """Load the DBC named by `cfg` (DbcSensorConfig) and compile what it names; ConfigError otherwise."""
    import cantools
    path = Path(cfg.file)
    if not path.is_file():
        raise ConfigError(f"device.dbc.file = {cfg.file!r}: no such file")
    try:
        db = cantools.database.load_file(str(path), strict=True)
    except Exception as exc:
        raise ConfigError(f"device.dbc.file = {cfg.file!r}: not a valid DBC ({type(exc).__name__}: {exc})") from None
    try:
        msg = db.get_message_by_name(cfg.message)
    except KeyError:
        names = ", ".join(m.name for m in db.messages) or "none"
        raise ConfigError(f"device.dbc.message = {cfg.message!r}: not in {path.name} (messages: {names})") from None
    by_name = {s.name: s for s in msg.signals}

    def field(setting: str, name: str) -> Field | None:
        if not name:
            return None
        if name not in by_name:
            raise ConfigError(f"device.dbc.{setting} = {name!r}: no such signal in message {msg.name} "
                              f"(signals: {', '.join(by_name)})")
        return compile_signal(by_name[name], msg.length, f"device.dbc.{setting}")

    angle = field("angle_signal", cfg.angle_signal)
    valid, counter, crc = field("valid_signal", cfg.valid_signal), field("counter_signal", cfg.counter_signal), \
        field("crc_signal", cfg.crc_signal)
    if crc is not None and (crc.length != 8 or crc.shift % 8 or crc.signed or crc.scale != 1 or crc.offset != 0):
        raise ConfigError(f"device.dbc.crc_signal = {cfg.crc_signal!r}: a CRC-8 must be one whole unsigned byte, "
                          "unscaled")
    if counter is not None and (counter.signed or counter.scale != 1 or counter.offset != 0 or counter.length < 2):
        raise ConfigError(f"device.dbc.counter_signal = {cfg.counter_signal!r}: must be an unscaled unsigned "
                          "counter of at least 2 bits")
    mux, mux_ids = None, ()
    sig = by_name[cfg.angle_signal]
    if sig.multiplexer_ids:
        mux_sig = next(s for s in msg.signals if s.is_multiplexer and s.name == sig.multiplexer_signal)
        mux, mux_ids = compile_signal(mux_sig, msg.length, "multiplexer of device.dbc.angle_signal"), \
            tuple(sig.multiplexer_ids)
    for setting, f in (("valid_signal", valid), ("counter_signal", counter), ("crc_signal", crc)):
        s = by_name.get(getattr(cfg, setting))
        if f is not None and s.multiplexer_ids and tuple(s.multiplexer_ids) != mux_ids:
            raise ConfigError(f"device.dbc.{setting} = {f.name!r}: on another multiplexer page than the angle signal")
    dbc_unit = {"deg": "deg", "\u00b0": "deg", "degree": "deg", "degrees": "deg", "rad": "rad", "mrad": "mrad",
                "urad": "urad", "\u00b5rad": "urad"}.get((sig.unit or "").strip().lower())
    if dbc_unit is not None and dbc_unit != cfg.unit:
        raise ConfigError(f"device.dbc.unit = {cfg.unit!r}, but {path.name} gives signal {sig.name} the unit "
                          f"{sig.unit!r}: every angle would be off by {UNIT_RAD[dbc_unit] / UNIT_RAD[cfg.unit]:.4g}x")
    send_type = str(getattr(msg, "send_type", None) or "")
    on_sync = cfg.sampling == "sync" or (cfg.sampling == "auto" and "sync" in send_type.lower())
    # the signal must hold every angle the supervisor can still accept, both ways
    per_unit = UNIT_RAD[cfg.unit]
    need = math.radians(sway_limit_deg) / per_unit
    lo, hi = angle.value_range
    for bound in (cfg.offset - need, cfg.offset + need):
        if not lo <= bound <= hi:
            raise ConfigError(f"device.dbc.angle_signal = {cfg.angle_signal!r}: its range [{lo:g}, {hi:g}] {cfg.unit} "
                              f"cannot hold +-safety.sway_limit_deg = {sway_limit_deg} deg around offset {cfg.offset:g}")
    return DbcMap(msg.frame_id, msg.is_extended_frame, msg.length, angle, valid, counter, crc, mux, mux_ids,
                  per_unit, cfg.sign, cfg.offset, cfg.valid_value, on_sync)


class DbcSensor(Device):
    name = "dbc"

    def __init__(self, exp, port: Port, lockstep: bool = False):
        from drivers.device import EXTENDED
        self.cfg = exp.device.dbc
        self.map = m = load_map(self.cfg, exp.safety.sway_limit_deg)
        self.rx_ids = frozenset({m.can_id | (EXTENDED if m.extended else 0)})
        self.sampled_on_sync = m.on_sync
        self._sway = Sample(period=1.0 / self.cfg.rate_hz)
        self.rejected = {"wrong_length": 0, "wrong_format": 0, "bad_crc": 0, "stale_counter": 0, "out_of_sequence": 0}
        self.accepted = self.lost = self.other_pages = self.resyncs = 0
        self._last_counter: int | None = None
        self._new_seq: tuple[int, int] | None = None
        self._gap = min(MAX_GAP, (1 << m.counter.length) // 2) if m.counter else 0
        self._since: dict[str, int] = {}
        self.map_name = f"DBC message {self.cfg.message} 0x{m.can_id:X}"
        self.last_rejection: str | None = None

    def _reject(self, reason: str, detail: str) -> None:
        self.rejected[reason] += 1
        self.last_rejection = f"{reason}: {detail}"
        self._since[reason] = self._since.get(reason, 0) + 1
        counts = ", ".join(f"{n} {k}" for k, n in self._since.items())
        self._sway.rejected_since = (f"frames of {self.map_name} arrive but are rejected ({counts} since the last "
                                     f"good one; last: {detail})")

    def handle(self, msg: can.Message, now: float) -> None:
        m = self.map
        if msg.is_remote_frame or msg.is_extended_id != m.extended:
            return self._reject("wrong_format", "remote frame or wrong identifier format")
        data = bytes(msg.data)
        if len(data) != m.dlc:
            return self._reject("wrong_length", f"DLC {len(data)}, expected {m.dlc}")
        if m.mux is not None and m.mux.raw(data) not in m.mux_ids:
            self.other_pages += 1
            return
        if m.crc is not None:
            at = m.dlc - 1 - m.crc.shift // 8 if m.crc.big_endian else m.crc.shift // 8
            if frame_crc(m.can_id, data[:at] + data[at + 1:]) != data[at]:
                return self._reject("bad_crc", f"crc 0x{data[at]:02x}")
        seq_step = 1
        if m.counter is not None:
            c = m.counter.raw(data)
            last = self._last_counter
            if last is not None:
                step = (c - last) % (1 << m.counter.length)
                if step == 0:
                    return self._reject("stale_counter", f"counter {c} repeated")
                if step > self._gap:
                    run = self._new_seq[1] + 1 if self._new_seq and (c - self._new_seq[0]) % (1 << m.counter.length) == 1 else 1
                    self._new_seq = (c, run)
                    if run < RESYNC_AFTER:
                        return self._reject("out_of_sequence", f"counter {c} after {last}")
                    self.resyncs += 1
                    step = 1
                self.lost += step - 1
                seq_step = step
            self._new_seq = None
            self._last_counter = c
        valid = m.valid is None or m.valid.raw(data) == m.valid_value
        self._sway.put(m.sway_of(data), valid, now, self._sway.seq + seq_step)
        self.accepted += 1
        if self._since:
            self._since.clear()
            self._sway.rejected_since = None

    def update(self, r: Reading, roles: frozenset[str], now: float) -> None:
        r.sway_angle = self._sway
        if self.rejected["stale_counter"] or self.rejected["out_of_sequence"]:
            r.alarm = r.alarm or (f"sway sensor frame out of sequence ({self.last_rejection}): a replayed frame, "
                                  "a second sender or a sensor that restarted")

    def forget_sequences(self) -> None:
        self._last_counter, self._new_seq = None, None

    @classmethod
    def measurement_model(cls, exp) -> dict:
        return {"sway_angle": load_map(exp.device.dbc, exp.safety.sway_limit_deg).quantise}

    def stats(self) -> dict:
        return {"frames_accepted": self.accepted, "frames_rejected": dict(self.rejected), "frames_lost": self.lost,
                "frames_resynced": self.resyncs, "other_mux_pages": self.other_pages}
