"""Black-box conformance of the virtual rig's emulated CiA 402 drive (node 1), from the standards.

Written from CiA 301 (CANopen application layer: NMT, heartbeat, SDO, PDO, SYNC, EMCY) and
CiA 402 (drive profile: controlword / statusword state machine, quick stop, fault reset), with the
drive's EDS (drivers/cia402/crane_drive.eds) as its datasheet. The rig runs as a subprocess
(`hil rig` with examples/lab.toml) on a `crane_local` channel of its own; this side is a plain
`canopen` master plus a raw frame log. No project module is imported: the drive is judged only by
what it puts on the bus.

Statusword (0x6041) patterns, CiA 402 state coding (x = not defined by the state):
  switch on disabled  xxxx xxxx x1xx 0000     ready to switch on   xxxx xxxx x01x 0001
  switched on         xxxx xxxx x01x 0011     operation enabled    xxxx xxxx x01x 0111
  quick stop active   xxxx xxxx x00x 0111     fault                xxxx xxxx x0xx 1000
Compared: bits 0-3, 5 (where the state defines it), 6 and 9 (remote: the controlword is processed,
which holds for a drive commanded over CAN). Masked off: bit 4 (voltage enabled: whether the power
stage's supply is present is a hardware fact, not a state), 7 (warning), 8 and 14-15 (manufacturer
specific), 10-13 (mode specific: target reached, internal limit active).
"""
from __future__ import annotations

import configparser
import itertools
import os
import shutil
import signal
import statistics
import struct
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import can
import canopen
import pytest
from canopen.sdo import SdoAbortedError, SdoCommunicationError

ROOT = Path(__file__).resolve().parents[2]
EDS = ROOT / "drivers" / "cia402" / "crane_drive.eds"
NODE = 1
CLIENT_ID = 0x20                      # this test's own node-id, for the heartbeats it produces

NMT_START, NMT_STOP, NMT_PREOP, NMT_RESET_NODE, NMT_RESET_COMM = 0x01, 0x02, 0x80, 0x81, 0x82
HB_BOOTUP, HB_STOPPED, HB_OPERATIONAL, HB_PREOP = 0x00, 0x04, 0x05, 0x7F

COB_EMCY, COB_TPDO1, COB_RPDO1, COB_SDO_TX = 0x80 + NODE, 0x180 + NODE, 0x200 + NODE, 0x580 + NODE
COB_HEARTBEAT = 0x700 + NODE
PDO_NOT_VALID = 1 << 31

ABORT_READ_ONLY = 0x06010002          # attempt to write a read-only object
ABORT_NO_OBJECT = 0x06020000          # object does not exist in the object dictionary
ABORT_NO_SUBINDEX = 0x06090011        # sub-index does not exist
ABORT_NOT_MAPPABLE = 0x06040041       # object cannot be mapped to the PDO
ABORT_PDO_TOO_LONG = 0x06040042       # number and length of the mapped objects exceed the PDO length
ABORT_LENGTH = {0x06070010, 0x06070012, 0x06070013}   # data type / length of service parameter mismatch

# (mask, value) of a statusword per state (see the module docstring)
SWITCH_ON_DISABLED = (0x024F, 0x0240)
READY_TO_SWITCH_ON = (0x026F, 0x0221)
SWITCHED_ON = (0x026F, 0x0223)
OPERATION_ENABLED = (0x026F, 0x0227)
QUICK_STOP_ACTIVE = (0x026F, 0x0207)
FAULT = (0x024F, 0x0208)

# controlword commands (CiA 402 command coding, bits 7 and 3..0)
CW_SHUTDOWN, CW_SWITCH_ON, CW_ENABLE_OP, CW_DISABLE_VOLTAGE = 0x0006, 0x0007, 0x000F, 0x0000
CW_QUICK_STOP, CW_DISABLE_OP, CW_FAULT_RESET = 0x0002, 0x0007, 0x0080

_channels = itertools.count()


@dataclass(frozen=True)
class Frame:
    t: float
    can_id: int
    data: bytes


class FrameLog(can.Listener):
    """Every frame the drive side puts on the channel, stamped on arrival (monotonic clock)."""

    def __init__(self) -> None:
        self.frames: list[Frame] = []
        self._cond = threading.Condition()

    def on_message_received(self, msg: can.Message) -> None:
        if msg.is_error_frame:
            return
        with self._cond:
            self.frames.append(Frame(time.monotonic(), msg.arbitration_id, bytes(msg.data)))
            self._cond.notify_all()

    def mark(self) -> int:
        with self._cond:
            return len(self.frames)

    def since(self, mark: int, can_id: int | None = None) -> list[Frame]:
        with self._cond:
            frames = self.frames[mark:]
        return [f for f in frames if can_id is None or f.can_id == can_id]

    def wait(self, pred, mark: int, timeout: float) -> Frame | None:
        """The first frame at or after `mark` for which pred(frame) holds, within `timeout` s."""
        end = time.monotonic() + timeout
        seen = mark
        with self._cond:
            while True:
                for f in self.frames[seen:]:
                    if pred(f):
                        return f
                seen = len(self.frames)
                left = end - time.monotonic()
                if left <= 0:
                    return None
                self._cond.wait(left)

    def wait_id(self, can_id: int, mark: int, timeout: float, data: bytes | None = None) -> Frame | None:
        return self.wait(lambda f: f.can_id == can_id and (data is None or f.data == data), mark, timeout)


def sw_is(sw: int, state: tuple[int, int]) -> bool:
    return sw & state[0] == state[1]


class Rig:
    """The rig subprocess and a canopen master on the same crane_local channel."""

    def __init__(self, net: canopen.Network, node: canopen.RemoteNode, log: FrameLog):
        self.net, self.node, self.log = net, node, log
        self.proc: subprocess.Popen | None = None
        self.out_path: Path | None = None
        self.summary: str | None = None

    # -- NMT, SYNC, raw PDOs -------------------------------------------------------------------
    def nmt(self, cs: int, node_id: int = NODE) -> None:
        self.net.send_message(0x000, bytes([cs, node_id]))

    def sync(self) -> None:
        self.net.sync.transmit()

    def rpdo(self, controlword: int, torque: int = 0) -> None:
        """RPDO1 in the EDS default mapping: controlword (U16) then target torque (I16)."""
        self.net.send_message(COB_RPDO1, struct.pack("<Hh", controlword, torque))

    def command(self, controlword: int, torque: int = 0) -> None:
        """A synchronous RPDO and the SYNC that makes the drive act on it (CiA 301)."""
        self.rpdo(controlword, torque)
        time.sleep(0.005)
        self.sync()

    def heartbeats(self, n: int, timeout: float = 2.0) -> list[Frame]:
        """The next n heartbeat frames of the drive (fails if they do not come)."""
        mark = self.log.mark()
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            got = self.log.since(mark, COB_HEARTBEAT)
            if len(got) >= n:
                return got[:n]
            time.sleep(0.01)
        raise AssertionError(f"fewer than {n} heartbeats in {timeout} s: {self.log.since(mark, COB_HEARTBEAT)}")

    def wait_heartbeat_state(self, state: int, timeout: float = 2.0) -> Frame:
        f = self.log.wait_id(COB_HEARTBEAT, self.log.mark(), timeout, bytes([state]))
        assert f is not None, f"no heartbeat with state 0x{state:02X} within {timeout} s"
        return f

    # -- SDO -----------------------------------------------------------------------------------
    def od(self, index: int, sub: int = 0):
        obj = self.node.object_dictionary[index]
        return obj if isinstance(obj, canopen.objectdictionary.ODVariable) else obj[sub]

    def read(self, index: int, sub: int = 0):
        return self.od(index, sub).decode_raw(self.node.sdo.upload(index, sub))

    def write(self, index: int, sub: int, value) -> None:
        self.node.sdo.download(index, sub, self.od(index, sub).encode_raw(value))

    @staticmethod
    def abort_of(fn) -> int | None:
        """The SDO abort code `fn` ends with, or None if it succeeded."""
        try:
            fn()
        except SdoAbortedError as e:
            return e.code
        return None

    def statusword(self) -> int:
        return self.read(0x6041)

    def wait_state(self, state: tuple[int, int], timeout: float = 2.0) -> int:
        """Poll the statusword until it shows `state`; returns the last statusword read."""
        end = time.monotonic() + timeout
        while True:
            sw = self.statusword()
            if sw_is(sw, state) or time.monotonic() > end:
                return sw
            time.sleep(0.02)

    def stays(self, state: tuple[int, int], seconds: float = 0.3) -> int | None:
        """None if the statusword shows `state` throughout `seconds`, else the first statusword that did not."""
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            sw = self.statusword()
            if not sw_is(sw, state):
                return sw
            time.sleep(0.03)
        return None

    def walk_to_operation_enabled(self) -> None:
        """NMT operational, then shutdown -> switch on -> enable operation by RPDO + SYNC."""
        self.nmt(NMT_START)
        time.sleep(0.05)
        for cw, state in ((CW_SHUTDOWN, READY_TO_SWITCH_ON), (CW_SWITCH_ON, SWITCHED_ON),
                          (CW_ENABLE_OP, OPERATION_ENABLED)):
            self.command(cw)
            sw = self.wait_state(state)
            assert sw_is(sw, state), f"controlword 0x{cw:04X}: statusword 0x{sw:04X}, expected {state}"


@pytest.fixture
def rig(tmp_path, monkeypatch):
    """Start `hil rig` on a fresh crane_local channel with examples/lab.toml; yield once the drive booted."""
    bus_dir = tmp_path / "bus"
    bus_dir.mkdir(mode=0o700)
    monkeypatch.setenv("HIL_LOCALBUS_DIR", str(bus_dir))
    shutil.copy(ROOT / "examples" / "lab.toml", tmp_path / "lab.toml")
    shutil.copy(ROOT / "examples" / "lab_psd.dbc", tmp_path / "lab_psd.dbc")
    channel = f"c402-{os.getpid()}-{next(_channels)}"

    log = FrameLog()
    net = canopen.Network()
    net.connect(interface="crane_local", channel=channel)
    net.notifier.add_listener(log)
    node = net.add_node(NODE, str(EDS))
    node.sdo.RESPONSE_TIMEOUT = 1.0
    r = Rig(net, node, log)
    r.out_path = tmp_path / "rig.log"
    out = open(r.out_path, "w")
    env = dict(os.environ, HIL_LOCALBUS_DIR=str(bus_dir))
    try:
        r.proc = subprocess.Popen(
            [sys.executable, "-m", "hil.cli", "rig", "-i", "crane_local", "-c", channel,
             "--config", str(tmp_path / "lab.toml"), "--no-telemetry"],
            cwd=ROOT, env=env, stdout=out, stderr=subprocess.STDOUT)
        boot = log.wait_id(COB_HEARTBEAT, 0, 20.0, bytes([HB_BOOTUP]))
        assert boot is not None, f"no boot-up from node {NODE} within 20 s:\n{r.out_path.read_text()}"
        time.sleep(0.05)
        yield r
    finally:
        if r.proc is not None:
            if r.proc.poll() is None:
                r.proc.send_signal(signal.SIGINT)
            try:
                r.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                r.proc.kill()
                r.proc.wait()
        out.close()
        net.disconnect()
        text = r.out_path.read_text()
        r.summary = next((ln for ln in text.splitlines() if ln.startswith("rig summary ")), None)
        print(r.summary or text[-2000:])


# ---------------------------------------------------------------------------------------------
# 1 + 7. NMT state machine, heartbeat producer, boot-up after resets (CiA 301 7.3.2, 7.2.8.3)
# ---------------------------------------------------------------------------------------------

def _reset_from_operational(rig, log, command: int, what: str) -> None:
    """From OPERATIONAL, an NMT reset: one boot-up (0x700+n, 00), then silence, as the communication
    defaults say (0x1017 = 0: no heartbeat)."""
    rig.nmt(NMT_START)
    rig.wait_heartbeat_state(HB_OPERATIONAL)
    mark = log.mark()
    rig.nmt(command)
    boot = log.wait_id(COB_HEARTBEAT, mark, 3.0)
    assert boot is not None and boot.data == b"\x00", f"after {what}: {boot}"
    after = log.mark()
    time.sleep(0.35)
    assert log.since(after, COB_HEARTBEAT) == [], f"heartbeat after {what} (0x1017 not reset to 0)"
    assert rig.read(0x1017) == 0


def _boots_into_preoperational(rig) -> None:
    rig.write(0x1017, 0, 50)
    assert {f.data for f in rig.heartbeats(3)} == {bytes([HB_PREOP])}, "not PRE-OPERATIONAL after boot-up"

def test_nmt_states_heartbeat_and_resets(rig):
    log = rig.log
    # boot-up (0x701 [00]) seen by the fixture; exactly one; then NMT PRE-OPERATIONAL by itself.
    assert [f.data for f in log.since(0, COB_HEARTBEAT)] == [b"\x00"]
    # Heartbeat producer time 0x1017 defaults to 0 = disabled: no heartbeat at all.
    assert rig.read(0x1017) == 0
    mark = log.mark()
    time.sleep(0.35)
    assert log.since(mark, COB_HEARTBEAT) == [], "heartbeat produced while 0x1017 = 0"

    # 0x1017 = 50 ms: one byte, the NMT state, 0x7F = pre-operational (reserved bit 7 = 0), every 50 ms
    rig.write(0x1017, 0, 50)
    assert rig.read(0x1017) == 50
    mark = log.mark()
    time.sleep(0.8)
    hb = log.since(mark, COB_HEARTBEAT)
    assert len(hb) >= 10, f"{len(hb)} heartbeats in 0.8 s at 50 ms"
    assert {f.data for f in hb} == {bytes([HB_PREOP])}, [f.data.hex() for f in hb]
    gaps = [b.t - a.t for a, b in zip(hb, hb[1:])]
    assert 0.035 <= statistics.median(gaps) <= 0.065, gaps

    # an NMT command addressed to another node is not for this one
    rig.nmt(NMT_START, node_id=5)
    assert {f.data for f in rig.heartbeats(4)} == {bytes([HB_PREOP])}
    # start, broadcast (node-id 0 addresses all nodes) -> OPERATIONAL
    rig.nmt(NMT_START, node_id=0)
    rig.wait_heartbeat_state(HB_OPERATIONAL)
    assert {f.data for f in rig.heartbeats(3)} == {bytes([HB_OPERATIONAL])}
    assert rig.read(0x1000) == 0x00020192          # SDO is served in OPERATIONAL

    # stop -> STOPPED: heartbeat goes on (error control stays active), SDO is not served at all
    rig.nmt(NMT_STOP)
    rig.wait_heartbeat_state(HB_STOPPED)
    assert {f.data for f in rig.heartbeats(3)} == {bytes([HB_STOPPED])}
    mark = log.mark()
    with pytest.raises(SdoCommunicationError):
        rig.node.sdo.upload(0x1000, 0)
    assert log.since(mark, COB_SDO_TX) == [], "the drive answered SDO in STOPPED"
    rig.sync()                                       # and no PDO in STOPPED
    time.sleep(0.2)
    assert log.since(mark, COB_TPDO1) == [], "TPDO sent in STOPPED"

    # enter pre-operational -> 0x7F, SDO served again
    rig.nmt(NMT_PREOP)
    rig.wait_heartbeat_state(HB_PREOP)
    assert {f.data for f in rig.heartbeats(3)} == {bytes([HB_PREOP])}
    assert rig.read(0x1000) == 0x00020192

    # reset communication (from OPERATIONAL): one boot-up, then PRE-OPERATIONAL; the communication
    # area (0x1000-0x1FFF) is back to its defaults (0x1017 = 0: no heartbeat), the application
    # area (0x6000-) is not touched by a communication reset
    rig.write(0x6072, 0, 700)
    _reset_from_operational(rig, log, NMT_RESET_COMM, "reset communication")
    assert rig.read(0x6072) == 700, "reset communication changed an application parameter"
    _boots_into_preoperational(rig)

    # reset node (application): one boot-up, 0x1017 = 0 again and 0x6072 back to its EDS default
    _reset_from_operational(rig, log, NMT_RESET_NODE, "reset node")
    assert rig.read(0x6072) == rig.od(0x6072).default == 1000
    _boots_into_preoperational(rig)
    assert len([f for f in log.since(0, COB_HEARTBEAT) if f.data == b"\x00"]) == 3   # one per boot


# ---------------------------------------------------------------------------------------------
# 2. SDO access to every object of the EDS (CiA 301 7.2.4, abort codes 7.2.4.3.17)
# ---------------------------------------------------------------------------------------------
# values that differ from the EDS default and lie in the object's value range
WRITE_VALUES = {
    (0x1005, 0): 0x00000085,
    (0x1016, 1): (0x7A << 16) | 1000,
    (0x1017, 0): 100,
    (0x1400, 1): PDO_NOT_VALID | (0x200 + NODE),
    (0x1800, 1): PDO_NOT_VALID | (0x180 + NODE),
    (0x6007, 0): 2,
    (0x6040, 0): CW_FAULT_RESET,          # outside FAULT: no transition (checked below)
    (0x605A, 0): 6,
    (0x6071, 0): 3,                       # 3 per mille, in SWITCH ON DISABLED: no torque
    (0x6072, 0): 800,
    (0x6073, 0): 900,
    (0x6075, 0): 29000,
    (0x6076, 0): 1200,
    (0x6084, 0): 400000,
    (0x6085, 0): 900000,
    (0x6087, 0): 1000,
    (0x60C2, 1): 1,
    (0x60C2, 2): -4,
}
# objects that measure something (their EDS "default" is not a promise of the value)
MEASURED = {0x6041, 0x6064, 0x606C, 0x6077, 0x6078}
# written by the PDO procedure in test_pdo_mapping; the transmission types separately below
PDO_PARAMS = {0x1400, 0x1600, 0x1800, 0x1A00}


def _entries(od):
    for obj in od.values():
        if isinstance(obj, canopen.objectdictionary.ODVariable):
            yield obj
        else:
            yield from obj.values()


def test_sdo_every_object(rig):
    od = rig.node.object_dictionary
    problems: list[str] = []
    entries = list(_entries(od))
    eds = configparser.ConfigParser(strict=False)
    eds.read(EDS)
    listed = {int(eds[sec][k], 0) for sec in ("MandatoryObjects", "OptionalObjects") for k in eds[sec]
              if k != "supportedobjects"}
    assert {e.index for e in entries} == listed               # every object the EDS lists is exercised

    # every readable entry answers with its data type's size and, unless measured, its EDS default
    for e in entries:
        if not e.readable:
            continue
        try:
            data = rig.node.sdo.upload(e.index, e.subindex)
        except SdoAbortedError as exc:
            problems.append(f"read 0x{e.index:04X}:{e.subindex}: abort 0x{exc.code:08X}")
            continue
        if len(data) != len(e) // 8:
            problems.append(f"read 0x{e.index:04X}:{e.subindex}: {len(data)} bytes, data type has {len(e) // 8}")
            continue
        value = e.decode_raw(data)
        if e.index not in MEASURED and value != e.default:
            problems.append(f"0x{e.index:04X}:{e.subindex} = {value!r} after boot, EDS default {e.default!r}")

    # read-only and const entries refuse writes with 0x06010002 and keep their value
    for e in entries:
        if e.writable:
            continue
        before = rig.read(e.index, e.subindex)
        attempt = (before + 1) if e.index != 0x6041 else 0x000F
        code = rig.abort_of(lambda: rig.write(e.index, e.subindex, attempt))
        if code != ABORT_READ_ONLY:
            problems.append(f"write {e.access_type} 0x{e.index:04X}:{e.subindex}: "
                            f"{'accepted' if code is None else f'abort 0x{code:08X}'}, expected 0x{ABORT_READ_ONLY:08X}")
        if e.index not in MEASURED and rig.read(e.index, e.subindex) != before:
            problems.append(f"0x{e.index:04X}:{e.subindex} changed by a refused write")

    # every writable entry (but the PDO mapping, see test_pdo_mapping) takes a new value and reads it back
    for e in entries:
        if not e.writable or e.index == 0x6060:
            continue
        key = (e.index, e.subindex)
        if e.index in PDO_PARAMS and key not in WRITE_VALUES:
            continue
        assert key in WRITE_VALUES, f"no test value for writable 0x{e.index:04X}:{e.subindex}"
        code = rig.abort_of(lambda: rig.write(e.index, e.subindex, WRITE_VALUES[key]))
        if code is not None:
            problems.append(f"write 0x{e.index:04X}:{e.subindex} = {WRITE_VALUES[key]!r}: abort 0x{code:08X}")
            continue
        got = rig.read(e.index, e.subindex)
        if got != WRITE_VALUES[key]:
            problems.append(f"0x{e.index:04X}:{e.subindex}: wrote {WRITE_VALUES[key]!r}, read {got!r}")
        if key == (0x6040, 0):
            sw = rig.statusword()
            if not sw_is(sw, SWITCH_ON_DISABLED):
                problems.append(f"controlword 0x0080 outside FAULT changed the state: statusword 0x{sw:04X}")
        rig.write(e.index, e.subindex, e.default)
        if rig.read(e.index, e.subindex) != e.default:
            problems.append(f"0x{e.index:04X}:{e.subindex}: default not restored")

    # transmission types: 1..240 = synchronous (every n-th SYNC); a drive may refuse a type it does
    # not support, but only with 0x06090030 (value range of parameter exceeded)
    for index, value in ((0x1400, 240), (0x1800, 2)):
        code = rig.abort_of(lambda: rig.write(index, 2, value))
        if code is None:
            if rig.read(index, 2) != value:
                problems.append(f"0x{index:04X}:2: wrote {value}, read {rig.read(index, 2)}")
            rig.write(index, 2, 1)
        elif code != 0x06090030:
            problems.append(f"0x{index:04X}:2 = {value}: abort 0x{code:08X}")

    # objects and sub-indices that do not exist; wrong data length
    for index, sub, expected in ((0x2000, 0, ABORT_NO_OBJECT), (0x6062, 0, ABORT_NO_OBJECT),
                                 (0x1018, 5, ABORT_NO_SUBINDEX), (0x60C2, 3, ABORT_NO_SUBINDEX)):
        code = rig.abort_of(lambda: rig.node.sdo.upload(index, sub))
        if code != expected:
            problems.append(f"read 0x{index:04X}:{sub}: {code and hex(code)}, expected 0x{expected:08X}")
        code = rig.abort_of(lambda: rig.node.sdo.download(index, sub, b"\x01\x00"))
        if code != expected:
            problems.append(f"write 0x{index:04X}:{sub}: {code and hex(code)}, expected 0x{expected:08X}")
    for data in (b"\x32\x00\x00\x00", b"\x32"):          # 0x1017 is UNSIGNED16
        code = rig.abort_of(lambda: rig.node.sdo.download(0x1017, 0, data))
        if code not in ABORT_LENGTH:
            problems.append(f"write {len(data)} bytes to U16 0x1017: {code and hex(code)}, expected one of "
                            f"{sorted(hex(c) for c in ABORT_LENGTH)}")
    if rig.read(0x1017) != 0:
        problems.append("0x1017 changed by a write of the wrong length")

    # modes of operation: 0x6502 bit 3 = profile torque (mode 4), bit 9 = cyclic synchronous torque
    # (mode 10); 0x6060 accepts both and 0x6061 follows
    assert rig.read(0x6502) == (1 << 3) | (1 << 9)
    for mode in (4, 10):
        code = rig.abort_of(lambda: rig.write(0x6060, 0, mode))
        if code is not None:
            problems.append(f"0x6060 = {mode}: abort 0x{code:08X}")
            continue
        if rig.read(0x6060) != mode:
            problems.append(f"0x6060 = {mode} reads back {rig.read(0x6060)}")
        end = time.monotonic() + 1.0
        while rig.read(0x6061) != mode and time.monotonic() < end:
            time.sleep(0.02)
        if rig.read(0x6061) != mode:
            problems.append(f"0x6061 = {rig.read(0x6061)} after 0x6060 = {mode}")
    for mode in (1, 3, 8):            # profile position, profile velocity, cyclic sync position: unsupported
        code = rig.abort_of(lambda: rig.write(0x6060, 0, mode))
        if code is None:
            problems.append(f"0x6060 = {mode} (not in 0x6502) accepted")
        if rig.read(0x6061) != 10:
            problems.append(f"0x6061 = {rig.read(0x6061)} after the refused mode {mode}, expected 10")

    assert not problems, "\n".join(problems)


# ---------------------------------------------------------------------------------------------
# 3. PDO mapping, PDO communication by NMT state, SYNC (CiA 301 7.2.2, 7.5.2.35-36)
# ---------------------------------------------------------------------------------------------
def test_pdo_mapping(rig):
    log, node = rig.log, rig.node
    rig.write(0x1017, 0, 50)

    # the default mapping as the EDS says
    node.tpdo.read()
    node.rpdo.read()
    tp, rp = node.tpdo[1], node.rpdo[1]
    assert (tp.cob_id, tp.enabled, tp.trans_type) == (COB_TPDO1, True, 1)
    assert [(v.index, v.length) for v in tp.map] == [(0x6041, 16), (0x6064, 32), (0x6078, 16)]
    assert (rp.cob_id, rp.enabled, rp.trans_type) == (COB_RPDO1, True, 1)
    assert [(v.index, v.length) for v in rp.map] == [(0x6040, 16), (0x6071, 16)]

    # PRE-OPERATIONAL: no PDO is sent on SYNC, a received RPDO is not processed
    mark = log.mark()
    rig.command(CW_SHUTDOWN)
    time.sleep(0.1)
    rig.sync()
    time.sleep(0.3)
    assert log.since(mark, COB_TPDO1) == [], "TPDO sent in PRE-OPERATIONAL"
    assert rig.read(0x6040) == 0, "RPDO processed in PRE-OPERATIONAL"
    assert sw_is(rig.statusword(), SWITCH_ON_DISABLED)

    # a valid PDO's mapping and COB-ID cannot be changed (first bit 31 of the COB-ID = 1, then
    # sub-index 0 = 0, then the entries: CiA 301's mapping procedure)
    refused = {
        "1A00:0 = 0 with TPDO1 valid": rig.abort_of(lambda: rig.write(0x1A00, 0, 0)),
        "1A00:1 with TPDO1 valid": rig.abort_of(lambda: rig.write(0x1A00, 1, 0x606C0020)),
        "1600:0 = 0 with RPDO1 valid": rig.abort_of(lambda: rig.write(0x1600, 0, 0)),
        "1600:2 with RPDO1 valid": rig.abort_of(lambda: rig.write(0x1600, 2, 0x60600008)),
        "1800:1 CAN-ID 0x182 with TPDO1 valid": rig.abort_of(lambda: rig.write(0x1800, 1, 0x182)),
        "1400:1 CAN-ID 0x202 with RPDO1 valid": rig.abort_of(lambda: rig.write(0x1400, 1, 0x202)),
    }
    rig.write(0x1800, 1, PDO_NOT_VALID | COB_TPDO1)
    refused["1A00:1 with TPDO1 invalid but 1A00:0 = 3"] = rig.abort_of(lambda: rig.write(0x1A00, 1, 0x606C0020))
    accepted = [k for k, code in refused.items() if code is None]
    assert not accepted, f"accepted although the PDO was valid / mapping enabled: {accepted}"
    assert [rig.read(0x1A00, s) for s in range(4)] == [3, 0x60410010, 0x60640020, 0x60780010]
    assert [rig.read(0x1600, s) for s in range(3)] == [2, 0x60400010, 0x60710010]
    assert rig.read(0x1400, 1) == COB_RPDO1

    # with TPDO1 invalid and its mapping disabled: a non-mappable object (0x6084, PDOMapping=0), an
    # object that does not exist, and 96 bits are refused, at the latest when sub-index 0 enables them
    rig.write(0x1A00, 0, 0)

    def try_mapping(entries):
        for i, entry in enumerate(entries, 1):
            code = rig.abort_of(lambda: rig.write(0x1A00, i, entry))
            if code is not None:
                return code
        return rig.abort_of(lambda: rig.write(0x1A00, 0, len(entries)))

    assert try_mapping([0x60840020]) == ABORT_NOT_MAPPABLE
    rig.write(0x1A00, 0, 0)
    assert try_mapping([0x20000010]) in (ABORT_NO_OBJECT, ABORT_NOT_MAPPABLE)
    rig.write(0x1A00, 0, 0)
    assert try_mapping([0x60640020, 0x60640020, 0x60640020]) == ABORT_PDO_TOO_LONG
    rig.write(0x1A00, 0, 0)

    # the new mappings through canopen's PdoMap: TPDO1 = statusword + velocity actual value (6 bytes),
    # RPDO1 = target torque, then controlword (the order reversed against the default)
    for pdo, objs in ((tp, (0x6041, 0x606C)), (rp, (0x6071, 0x6040))):
        pdo.read()
        pdo.clear()
        for idx in objs:
            pdo.add_variable(idx)
        pdo.trans_type = 1
        pdo.enabled = True
        pdo.save()
    assert [rig.read(0x1A00, s) for s in range(3)] == [2, 0x60410010, 0x606C0020]
    assert rig.read(0x1800, 1) == COB_TPDO1
    assert [rig.read(0x1600, s) for s in range(3)] == [2, 0x60710010, 0x60400010]
    assert rig.read(0x1400, 1) == COB_RPDO1

    rig.nmt(NMT_START)
    rig.wait_heartbeat_state(HB_OPERATIONAL)

    # one TPDO per SYNC (transmission type 1), 6 bytes, statusword then velocity actual value
    tpdos = []
    for _ in range(5):
        mark = log.mark()
        rig.sync()
        f = log.wait_id(COB_TPDO1, mark, 1.0)
        assert f is not None, "no TPDO1 answered a SYNC in OPERATIONAL"
        time.sleep(0.04)
        tpdos += log.since(mark, COB_TPDO1)
    assert len(tpdos) == 5, [f.data.hex() for f in tpdos]
    for f in tpdos:
        assert len(f.data) == 6, f"TPDO1 {f.data.hex()}: mapping is 16 + 32 bits"
        sw, vel = struct.unpack("<Hi", f.data)
        assert sw_is(sw, SWITCH_ON_DISABLED), f"statusword 0x{sw:04X} in TPDO1"
        assert abs(vel) < 1000, f"velocity actual {vel} of a drive at rest"
    mark = log.mark()                                           # canopen decodes the same frames
    rig.sync()
    assert log.wait_id(COB_TPDO1, mark, 1.0) is not None
    time.sleep(0.05)
    assert sw_is(tp["Statusword"].raw, SWITCH_ON_DISABLED)

    # a synchronous RPDO is only acted on at the next SYNC, in the mapped order (torque, controlword)
    rp["Target torque"].raw = 0
    rp["Controlword"].raw = CW_SHUTDOWN
    rp.transmit()
    time.sleep(0.25)
    sw = rig.statusword()
    assert sw_is(sw, SWITCH_ON_DISABLED), f"synchronous RPDO acted on before SYNC: 0x{sw:04X}"
    rig.sync()
    sw = rig.wait_state(READY_TO_SWITCH_ON)
    assert sw_is(sw, READY_TO_SWITCH_ON), f"RPDO (torque, controlword 0x0006) + SYNC: statusword 0x{sw:04X}"
    assert (rig.read(0x6040), rig.read(0x6071)) == (CW_SHUTDOWN, 0)
    mark = log.mark()
    rig.sync()
    f = log.wait_id(COB_TPDO1, mark, 1.0)
    assert f is not None and sw_is(struct.unpack("<H", f.data[:2])[0], READY_TO_SWITCH_ON)

    # CiA 301 7.5.2.36: an RPDO shorter than its mapping is not processed, and the device shall
    # send EMCY 8210h (it supports EMCY); a longer one is processed with its first bytes
    deviations: list[str] = []
    mark = log.mark()
    rig.net.send_message(COB_RPDO1, struct.pack("<h", 0))          # torque only, no controlword
    rig.sync()
    time.sleep(0.25)
    assert rig.read(0x6040) == CW_SHUTDOWN and sw_is(rig.statusword(), READY_TO_SWITCH_ON), \
        "an RPDO shorter than its mapping was processed"
    codes = [struct.unpack_from("<H", f.data)[0] for f in log.since(mark, COB_EMCY) if len(f.data) == 8]
    if 0x8210 not in codes:
        deviations.append(f"no EMCY 0x8210 after an RPDO of 2 bytes for a 4-byte mapping (EMCY seen: "
                          f"{[f.data.hex() for f in log.since(mark, COB_EMCY)]})")
    rig.net.send_message(COB_RPDO1, struct.pack("<hH", 0, CW_SWITCH_ON) + b"\xAA\xBB\xCC\xDD")
    rig.sync()
    sw = rig.wait_state(SWITCHED_ON)
    if not sw_is(sw, SWITCHED_ON) or rig.read(0x6040) != CW_SWITCH_ON:
        deviations.append(f"an 8-byte RPDO for a 4-byte mapping (controlword 0x0007) was not processed: "
                          f"statusword 0x{sw:04X}, 0x6040 = 0x{rig.read(0x6040):04X}")

    # transmission type 2 (accepted by the drive, see test_sdo_every_object): TPDO on every 2nd SYNC
    rig.write(0x1800, 1, PDO_NOT_VALID | COB_TPDO1)
    rig.write(0x1800, 2, 2)
    rig.write(0x1800, 1, COB_TPDO1)
    mark = log.mark()
    for _ in range(6):
        rig.sync()
        time.sleep(0.06)
    time.sleep(0.1)
    n = len(log.since(mark, COB_TPDO1))
    if n != 3:
        deviations.append(f"transmission type 2: {n} TPDOs for 6 SYNCs, expected 3")
    rig.write(0x1800, 1, PDO_NOT_VALID | COB_TPDO1)
    rig.write(0x1800, 2, 1)
    rig.write(0x1800, 1, COB_TPDO1)

    # back in PRE-OPERATIONAL: RPDO + SYNC change nothing, no TPDO
    rig.nmt(NMT_PREOP)
    rig.wait_heartbeat_state(HB_PREOP)
    time.sleep(0.05)
    cw_before, sw_before = rig.read(0x6040), rig.statusword()
    mark = log.mark()
    rp["Controlword"].raw = CW_DISABLE_VOLTAGE if cw_before != CW_DISABLE_VOLTAGE else CW_SHUTDOWN
    rp.transmit()
    time.sleep(0.01)
    rig.sync()
    time.sleep(0.3)
    assert log.since(mark, COB_TPDO1) == [], "TPDO sent in PRE-OPERATIONAL"
    assert rig.read(0x6040) == cw_before, "RPDO processed in PRE-OPERATIONAL"
    assert rig.statusword() & 0x026F == sw_before & 0x026F

    # OPERATIONAL again: the SYNC consumer follows its COB-ID 0x1005 (CiA 301 7.5.2.5)
    rig.write(0x6040, 0, CW_DISABLE_VOLTAGE)
    rig.nmt(NMT_START)
    rig.wait_heartbeat_state(HB_OPERATIONAL)
    rig.write(0x1005, 0, 0x85)
    assert rig.read(0x1005) == 0x85
    mark = log.mark()
    rig.net.send_message(0x85, b"")
    if log.wait_id(COB_TPDO1, mark, 1.0) is None:
        deviations.append("no TPDO answered a SYNC on COB-ID 0x085 with 0x1005 = 0x085")
    time.sleep(0.1)
    mark = log.mark()
    rig.sync()                                                      # 0x080: no longer the SYNC
    time.sleep(0.3)
    if log.since(mark, COB_TPDO1):
        deviations.append(f"TPDO answered COB-ID 0x080 although 0x1005 = 0x085: "
                          f"{[f.data.hex() for f in log.since(mark, COB_TPDO1)]}")
    assert not deviations, "\n".join(deviations)


# ---------------------------------------------------------------------------------------------
# 4. CiA 402 state machine by controlword over a synchronous RPDO
# ---------------------------------------------------------------------------------------------
def test_cia402_state_walk(rig):
    rig.write(0x6060, 0, 10)                   # cyclic synchronous torque, target torque 0 throughout
    sw = rig.statusword()
    assert sw_is(sw, SWITCH_ON_DISABLED), f"after boot-up: statusword 0x{sw:04X}"
    rig.nmt(NMT_START)
    time.sleep(0.1)

    def step(cw: int, state: tuple[int, int], what: str) -> None:
        rig.command(cw)
        sw = rig.wait_state(state)
        assert sw_is(sw, state), f"{what}: controlword 0x{cw:04X} -> statusword 0x{sw:04X}, expected {state}"
        mark = rig.log.mark()
        rig.sync()                             # the TPDO of the next SYNC reports the same state
        f = rig.log.wait_id(COB_TPDO1, mark, 1.0)
        assert f is not None, "no TPDO1"
        assert len(f.data) == 8                # default mapping: statusword, position (I32), current (I16)
        tsw = struct.unpack_from("<H", f.data)[0]
        assert sw_is(tsw, state), f"{what}: TPDO1 statusword 0x{tsw:04X}"

    def stays(cw: int, state: tuple[int, int], what: str) -> None:
        rig.command(cw)
        time.sleep(0.05)
        bad = rig.stays(state, 0.3)
        assert bad is None, f"{what}: controlword 0x{cw:04X} left the state: statusword 0x{bad:04X}"

    # commands that have no transition from SWITCH ON DISABLED
    stays(CW_ENABLE_OP, SWITCH_ON_DISABLED, "enable operation in switch on disabled")
    stays(CW_SWITCH_ON, SWITCH_ON_DISABLED, "switch on in switch on disabled")
    # the acting happens at the SYNC, not at the RPDO
    rig.rpdo(CW_SHUTDOWN)
    time.sleep(0.25)
    assert sw_is(rig.statusword(), SWITCH_ON_DISABLED), "synchronous RPDO acted on before SYNC"
    step(CW_SHUTDOWN, READY_TO_SWITCH_ON, "transition 2 (shutdown)")
    step(CW_SWITCH_ON, SWITCHED_ON, "transition 3 (switch on)")
    step(CW_ENABLE_OP, OPERATION_ENABLED, "transition 4 (enable operation)")
    step(CW_DISABLE_OP, SWITCHED_ON, "transition 5 (disable operation)")
    step(CW_SHUTDOWN, READY_TO_SWITCH_ON, "transition 6 (shutdown)")
    step(CW_DISABLE_VOLTAGE, SWITCH_ON_DISABLED, "transition 7 (disable voltage)")
    step(CW_SHUTDOWN, READY_TO_SWITCH_ON, "transition 2")
    step(CW_SWITCH_ON, SWITCHED_ON, "transition 3")
    step(CW_ENABLE_OP, OPERATION_ENABLED, "transition 4")
    step(CW_SHUTDOWN, READY_TO_SWITCH_ON, "transition 8 (shutdown)")
    step(CW_SWITCH_ON, SWITCHED_ON, "transition 3")
    step(CW_ENABLE_OP, OPERATION_ENABLED, "transition 4")
    step(CW_DISABLE_VOLTAGE, SWITCH_ON_DISABLED, "transition 9 (disable voltage)")
    step(CW_SHUTDOWN, READY_TO_SWITCH_ON, "transition 2")
    step(CW_SWITCH_ON, SWITCHED_ON, "transition 3")
    step(CW_DISABLE_VOLTAGE, SWITCH_ON_DISABLED, "transition 10 (disable voltage)")
    step(CW_SHUTDOWN, READY_TO_SWITCH_ON, "transition 2")
    step(CW_QUICK_STOP, SWITCH_ON_DISABLED, "transition 7 (quick stop)")
    step(CW_SHUTDOWN, READY_TO_SWITCH_ON, "transition 2")
    step(CW_SWITCH_ON, SWITCHED_ON, "transition 3")
    step(CW_QUICK_STOP, SWITCH_ON_DISABLED, "transition 10 (quick stop)")
    # the same walk over SDO, with NMT in PRE-OPERATIONAL (SDO access to 0x6040)
    rig.nmt(NMT_PREOP)
    time.sleep(0.1)
    for cw, state in ((CW_SHUTDOWN, READY_TO_SWITCH_ON), (CW_SWITCH_ON, SWITCHED_ON),
                      (CW_ENABLE_OP, OPERATION_ENABLED), (CW_DISABLE_VOLTAGE, SWITCH_ON_DISABLED)):
        rig.write(0x6040, 0, cw)
        sw = rig.wait_state(state)
        assert sw_is(sw, state), f"SDO controlword 0x{cw:04X}: statusword 0x{sw:04X}, expected {state}"
    # "switch on + enable operation" (0xxx 1111) in READY TO SWITCH ON: transition 3, then 4 by itself
    rig.nmt(NMT_START)
    time.sleep(0.1)
    step(CW_SHUTDOWN, READY_TO_SWITCH_ON, "transition 2")
    step(CW_ENABLE_OP, OPERATION_ENABLED, "transitions 3+4 (switch on + enable operation)")
    step(CW_DISABLE_VOLTAGE, SWITCH_ON_DISABLED, "transition 9")


# ---------------------------------------------------------------------------------------------
# 5. Quick stop and its option code 0x605A (CiA 402)
# ---------------------------------------------------------------------------------------------
def test_quick_stop_option_codes(rig):
    rig.write(0x6060, 0, 10)
    # 0x605A = 2: slow down on the quick stop ramp, then SWITCH ON DISABLED (transitions 11, 12)
    assert rig.read(0x605A) == 2
    rig.walk_to_operation_enabled()
    rig.command(CW_QUICK_STOP)
    sw = rig.wait_state(SWITCH_ON_DISABLED, 2.0)
    assert sw_is(sw, SWITCH_ON_DISABLED), f"quick stop with 0x605A = 2: statusword 0x{sw:04X}"
    assert rig.stays(SWITCH_ON_DISABLED, 0.3) is None

    # 0x605A = 6: slow down on the quick stop ramp and stay in QUICK STOP ACTIVE
    rig.write(0x605A, 0, 6)
    for cw, state in ((CW_SHUTDOWN, READY_TO_SWITCH_ON), (CW_SWITCH_ON, SWITCHED_ON),
                      (CW_ENABLE_OP, OPERATION_ENABLED)):
        rig.command(cw)
        assert sw_is(rig.wait_state(state), state)
    rig.command(CW_QUICK_STOP)
    sw = rig.wait_state(QUICK_STOP_ACTIVE, 2.0)
    assert sw_is(sw, QUICK_STOP_ACTIVE), f"quick stop with 0x605A = 6: statusword 0x{sw:04X}"
    assert sw & 0x0020 == 0, "statusword bit 5 (quick stop, low active) set in QUICK STOP ACTIVE"
    time.sleep(0.5)                            # the ramp is over long since: still there
    bad = rig.stays(QUICK_STOP_ACTIVE, 0.3)
    assert bad is None, f"0x605A = 6 left QUICK STOP ACTIVE by itself: 0x{bad:04X}"
    # shutdown and switch on have no transition out of QUICK STOP ACTIVE
    for cw in (CW_SHUTDOWN, CW_SWITCH_ON):
        rig.command(cw)
        time.sleep(0.05)
        bad = rig.stays(QUICK_STOP_ACTIVE, 0.3)
        assert bad is None, f"controlword 0x{cw:04X} left QUICK STOP ACTIVE: 0x{bad:04X}"
    # enable operation: transition 16 (option codes 5-8)
    rig.command(CW_ENABLE_OP)
    sw = rig.wait_state(OPERATION_ENABLED)
    assert sw_is(sw, OPERATION_ENABLED), f"transition 16: statusword 0x{sw:04X}"
    # again, and out by disable voltage: transition 12
    rig.command(CW_QUICK_STOP)
    assert sw_is(rig.wait_state(QUICK_STOP_ACTIVE), QUICK_STOP_ACTIVE)
    rig.command(CW_DISABLE_VOLTAGE)
    sw = rig.wait_state(SWITCH_ON_DISABLED)
    assert sw_is(sw, SWITCH_ON_DISABLED), f"disable voltage in QUICK STOP ACTIVE: statusword 0x{sw:04X}"


# ---------------------------------------------------------------------------------------------
# 6. Heartbeat consumer -> abort connection (0x6007 = 1) -> FAULT, EMCY, fault reset
# ---------------------------------------------------------------------------------------------
def test_heartbeat_loss_fault_emcy_and_fault_reset(rig):
    log = rig.log
    rig.write(0x6060, 0, 10)
    rig.write(0x6007, 0, 1)                    # abort connection option: fault signal
    assert rig.read(0x6007) == 1
    # 400 ms: long enough that a loaded 2-core host cannot starve this test's heartbeat thread past it
    rig.write(0x1016, 1, (CLIENT_ID << 16) | 400)
    assert rig.read(0x1016, 1) == (CLIENT_ID << 16) | 400
    own_hb = rig.net.send_periodic(0x700 + CLIENT_ID, bytes([HB_OPERATIONAL]), 0.02)
    try:
        time.sleep(0.3)
        rig.walk_to_operation_enabled()
        mark = log.mark()
        time.sleep(0.4)                        # heartbeats keep coming: nothing happens
        assert log.since(mark, COB_EMCY) == []
        assert sw_is(rig.statusword(), OPERATION_ENABLED)

        # fault reset bit outside FAULT: no transition, no EMCY
        rig.command(CW_ENABLE_OP | CW_FAULT_RESET)
        time.sleep(0.05)
        bad = rig.stays(OPERATION_ENABLED, 0.3)
        assert bad is None, f"controlword 0x008F in OPERATION ENABLED: statusword 0x{bad:04X}"
        assert log.since(mark, COB_EMCY) == []
    finally:
        own_hb.stop()
    # the consumer misses our heartbeat for 400 ms -> heartbeat event -> abort connection -> FAULT
    mark = log.mark()
    t_stop = time.monotonic()
    emcy = log.wait_id(COB_EMCY, mark, 3.0)
    assert emcy is not None, "no EMCY after the consumed heartbeat stopped"
    assert len(emcy.data) == 8, f"EMCY {emcy.data.hex()}: 8 bytes"
    code, register = struct.unpack_from("<HB", emcy.data)
    assert code == 0x8130, f"EMCY error code 0x{code:04X}, expected 0x8130 (life guard / heartbeat error)"
    assert register & 0x01, f"EMCY error register 0x{register:02X}: bit 0 (generic error) not set"
    assert 0.36 <= emcy.t - t_stop <= 1.5, f"EMCY {emcy.t - t_stop:.3f} s after the last heartbeat"
    sw = rig.wait_state(FAULT)
    assert sw_is(sw, FAULT), f"after the heartbeat loss: statusword 0x{sw:04X}, expected FAULT"
    assert sw & 0x0008
    assert rig.read(0x603F) == 0x8130, f"0x603F = 0x{rig.read(0x603F):04X}"
    assert rig.read(0x1001) & 0x01, "0x1001 bit 0 (generic error) clear in FAULT"

    # fault reset is the rising edge of bit 7: the bit already high, or enable operation, does nothing
    rig.write(0x6040, 0, CW_ENABLE_OP | CW_FAULT_RESET)        # bit 7 stays 1: no edge
    bad = rig.stays(FAULT, 0.3)
    assert bad is None, f"bit 7 held high (no rising edge) left FAULT: statusword 0x{bad:04X}"
    rig.write(0x6040, 0, CW_ENABLE_OP)                          # bit 7 falls
    bad = rig.stays(FAULT, 0.3)
    assert bad is None, f"enable operation left FAULT: statusword 0x{bad:04X}"
    mark = log.mark()
    rig.write(0x6040, 0, CW_FAULT_RESET)                        # rising edge: transition 15
    sw = rig.wait_state(SWITCH_ON_DISABLED)
    assert sw_is(sw, SWITCH_ON_DISABLED), f"fault reset: statusword 0x{sw:04X}"
    reset = log.wait_id(COB_EMCY, mark, 1.0)
    assert reset is not None, "no EMCY 'error reset' after the fault was cleared"
    assert len(reset.data) == 8 and struct.unpack_from("<HB", reset.data) == (0x0000, 0x00), reset.data.hex()
    assert rig.read(0x1001) == 0
    rig.write(0x6040, 0, CW_DISABLE_VOLTAGE)
    assert rig.stays(SWITCH_ON_DISABLED, 0.3) is None
    assert len(log.since(mark, COB_EMCY)) == 1, [f.data.hex() for f in log.since(mark, COB_EMCY)]

