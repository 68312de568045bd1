"""CiA 402: the profile (statusword, controlword, the state machine), and the backend's frame path
and alarms without a bus. Across processes: tests/hil/process/test_lab_rig.py."""
import math
from pathlib import Path
import struct

import can
import pytest

from drivers.cia402 import profile as p402
from drivers.cia402.device import _TPDO, Cia402Drive
from drivers.cia402.profile import Cw, State
from drivers.device import DriveCommand, DriveState, Port, Reading
from hil.config import load_config
from tests.drivers.test_dbc_sensor import LAB


@pytest.mark.parametrize("state", list(State))
def test_statusword_round_trip_with_unrelated_bits_set(state):
    sw = p402.STATUSWORD[state] | p402.SW_REMOTE | 0x1000
    if state in (State.SWITCHED_ON, State.OPERATION_ENABLED):
        sw |= p402.SW_VOLTAGE_ENABLED
    assert p402.decode_statusword(sw) is state


@pytest.mark.parametrize("start, cw, prev, end", [
    (State.SWITCH_ON_DISABLED, Cw.SHUTDOWN, 0, State.READY),                     # 2
    (State.READY, Cw.SWITCH_ON, 0, State.SWITCHED_ON),                           # 3
    (State.SWITCHED_ON, Cw.ENABLE_OPERATION, 0, State.OPERATION_ENABLED),        # 4
    (State.OPERATION_ENABLED, Cw.SWITCH_ON, 0, State.SWITCHED_ON),               # 5
    (State.SWITCHED_ON, Cw.SHUTDOWN, 0, State.READY),                            # 6
    (State.READY, Cw.DISABLE_VOLTAGE, 0, State.SWITCH_ON_DISABLED),              # 7
    (State.OPERATION_ENABLED, Cw.SHUTDOWN, 0, State.READY),                      # 8
    (State.OPERATION_ENABLED, Cw.DISABLE_VOLTAGE, 0, State.SWITCH_ON_DISABLED),  # 9
    (State.SWITCHED_ON, Cw.DISABLE_VOLTAGE, 0, State.SWITCH_ON_DISABLED),        # 10
    (State.OPERATION_ENABLED, Cw.QUICK_STOP, 0, State.QUICK_STOP_ACTIVE),        # 11
    (State.QUICK_STOP_ACTIVE, Cw.DISABLE_VOLTAGE, 0, State.SWITCH_ON_DISABLED),  # 12
    (State.FAULT, Cw.FAULT_RESET, 0, State.SWITCH_ON_DISABLED),                  # 15, on the rising edge
    (State.FAULT, Cw.FAULT_RESET, 0x80, State.FAULT),                            # ... not on a held bit 7
    (State.FAULT, Cw.ENABLE_OPERATION, 0, State.FAULT),                          # nothing else leaves FAULT
    (State.FAULT, Cw.DISABLE_VOLTAGE, 0, State.FAULT),
    (State.FAULT_REACTION, Cw.FAULT_RESET, 0, State.FAULT_REACTION),             # no command during the reaction
    (State.FAULT_REACTION, Cw.DISABLE_VOLTAGE, 0, State.FAULT_REACTION),
    (State.QUICK_STOP_ACTIVE, Cw.ENABLE_OPERATION, 0, State.QUICK_STOP_ACTIVE),  # option 2: no way back into torque
    (State.QUICK_STOP_ACTIVE, Cw.SHUTDOWN, 0, State.QUICK_STOP_ACTIVE),
    (State.SWITCH_ON_DISABLED, Cw.ENABLE_OPERATION, 0, State.SWITCH_ON_DISABLED),  # no skipping the sequence
    (State.READY, Cw.ENABLE_OPERATION, 0, State.OPERATION_ENABLED),             # 3 + 4 (CiA 402's command table)
    (State.READY, Cw.QUICK_STOP, 0, State.SWITCH_ON_DISABLED),                   # 7 by quick stop
    (State.SWITCHED_ON, Cw.QUICK_STOP, 0, State.SWITCH_ON_DISABLED),             # 10 by quick stop
    (State.SWITCH_ON_DISABLED, Cw.QUICK_STOP, 0, State.SWITCH_ON_DISABLED),
    (State.OPERATION_ENABLED, 0x000E, 0, State.READY),                           # 0x000E is shutdown too (bit 3 x)
    (State.SWITCH_ON_DISABLED, 0x000E, 0, State.READY),
    (State.OPERATION_ENABLED, 0x008F, 0, State.OPERATION_ENABLED),               # bit 7 outside FAULT: nothing
    (State.READY, 0x0080, 0, State.READY),
    (State.SWITCH_ON_DISABLED, 0x0080, 0, State.SWITCH_ON_DISABLED),
    (State.OPERATION_ENABLED, 0x0001, 0, State.SWITCH_ON_DISABLED),              # bit 1 clear: disable voltage
    (State.OPERATION_ENABLED, 0x000B, 0, State.QUICK_STOP_ACTIVE),               # x01x: quick stop
])
def test_every_transition(start, cw, prev, end):
    assert p402.next_state(start, int(cw), prev) is end


@pytest.mark.parametrize("code, back", [(1, False), (2, False), (5, True), (6, True)])
def test_quick_stop_active_is_left_by_enable_operation_only_with_option_codes_5_to_8(code, back):
    s = p402.next_state(State.QUICK_STOP_ACTIVE, int(Cw.ENABLE_OPERATION), int(Cw.QUICK_STOP), code)
    assert s is (State.OPERATION_ENABLED if back else State.QUICK_STOP_ACTIVE)             # 16
    assert p402.next_state(State.QUICK_STOP_ACTIVE, 0, 0, code) is State.SWITCH_ON_DISABLED  # 12 always


def test_walking_towards_enabled_takes_three_commands():
    s, cmds = State.SWITCH_ON_DISABLED, []
    while s is not State.OPERATION_ENABLED:
        cw = p402.step_towards_enabled(s)
        cmds.append(cw)
        s = p402.next_state(s, int(cw), 0)
    assert cmds == [Cw.SHUTDOWN, Cw.SWITCH_ON, Cw.ENABLE_OPERATION]


def test_target_torque_is_per_mille_of_the_rated_torque_not_of_the_rated_current():
    # 15 A on a K_t 0.0412 N m/A motor is 0.618 N m; of a 1.236 N m rated torque that is 500 per mille
    assert p402.torque_permille(15.0, 0.0412, 1.236) == 500
    # a drive whose rated torque is 1 N m (not K_t x rated current): 618 per mille for the same 0.618 N m
    assert p402.torque_permille(15.0, 0.0412, 1.0) == 618
    kt, rt = 0.0412, 1.236
    assert p402.current_of_torque_permille(p402.torque_permille(-7.49, kt, rt), kt, rt) == pytest.approx(-7.5, abs=0.03)
    assert p402.torque_permille(1e6, kt, rt) == 32767 and p402.torque_permille(-1e6, kt, rt) == -32768
    assert p402.current_of_permille(250, 30.0) == pytest.approx(7.5)          # 0x6078: per mille of 0x6075
    assert p402.emcy_text(0x8250) == "EMCY 0x8250 (RPDO timeout)"
    assert p402.emcy_text(0x2311).startswith("EMCY 0x2311 (")


class Sent:
    def __init__(self):
        self.frames = []

    def send(self, msg, timeout=None):
        self.frames.append(msg)


def drive() -> tuple[Cia402Drive, Sent]:
    exp = load_config(LAB)
    bus = Sent()
    d = Cia402Drive(exp, Port(bus))
    return d, bus


def tpdo(d, sw: int, pos: int, cur: int = 0, t: float = 0.0) -> None:
    d.handle(can.Message(arbitration_id=d.tpdo_id, data=_TPDO.pack(sw, pos, cur), is_extended_id=False,
                         timestamp=t), t)


def test_tpdo_gives_crank_angle_state_and_current_and_answers_the_sync():
    d, bus = drive()
    token = d.command(DriveCommand(enable=True), 0)
    d.on_sync()
    tpdo(d, 0x0027, 819200 // 4, 500)
    r = Reading()
    d.update(r, frozenset({"drive"}), 0.0)
    assert r.crank_angle.value == pytest.approx(math.pi / 2) and r.drive_state is DriveState.ENABLED
    assert r.measured_current == pytest.approx(15.0) and r.answered == token == 1
    cw, torque = struct.unpack("<Hh", bus.frames[-1].data)
    assert cw == Cw.SHUTDOWN and torque == 0             # from "switch on disabled": one step at a time, no torque


def test_torque_only_when_operation_enabled_and_the_stop_commands():
    d, bus = drive()
    d.statusword = 0x0027
    d.command(DriveCommand(12.0, enable=True), 0)
    assert struct.unpack("<Hh", bus.frames[-1].data) == (int(Cw.ENABLE_OPERATION), 400)
    d.command(DriveCommand(12.0, enable=True, quick_stop=True), 1)
    assert struct.unpack("<Hh", bus.frames[-1].data) == (int(Cw.QUICK_STOP), 0)
    d.command(DriveCommand(fault_reset=True), 2)
    d.command(DriveCommand(fault_reset=True), 3)
    d.command(DriveCommand(fault_reset=True), 4)
    assert [struct.unpack("<Hh", f.data)[0] for f in bus.frames[-3:]] == [0x80, 0x00, 0x80]   # rising edges


def test_fault_names_the_emcy_and_heartbeat_loss_and_restart_raise_alarms():
    d, _ = drive()
    d._started, d.t_heartbeat, d.nmt_state = True, 0.0, 0x05
    tpdo(d, 0x0008, 0)
    d.handle(can.Message(arbitration_id=d.emcy_id, data=struct.pack("<HB5s", 0xFF02, 1, b""), is_extended_id=False), 0.0)
    r = Reading()
    d.update(r, frozenset({"drive"}), 0.1)
    assert r.drive_state is DriveState.FAULT and r.fault == "EMCY 0xFF02 (fault injected by the operator)"
    assert r.alarm is None
    d.update(r, frozenset({"drive"}), 0.26)              # 260 ms without a heartbeat, limit 250 ms
    assert r.alarm.startswith("CiA 402 drive node 1: heartbeat lost (260 ms")
    d.handle(can.Message(arbitration_id=d.hb_id, data=b"\x00", is_extended_id=False), 0.27)
    d.update(r, frozenset({"drive"}), 0.27)
    assert "boot-up message during the run" in r.alarm
    d2, _ = drive()
    d2._started, d2.t_heartbeat = True, 0.0
    d2.handle(can.Message(arbitration_id=d2.hb_id, data=b"\x7f", is_extended_id=False), 0.01)
    d2.update(r, frozenset({"drive"}), 0.01)
    assert "left OPERATIONAL (NMT state PRE-OPERATIONAL)" in r.alarm


def test_a_second_master_and_bad_frames_are_counted():
    d, _ = drive()
    d.handle(can.Message(arbitration_id=d.rpdo_id, data=b"\x0f\x00\x00\x10", is_extended_id=False), 0.0)
    d.handle(can.Message(arbitration_id=d.tpdo_id, data=b"\x27\x00", is_extended_id=False), 0.0)
    d.handle(can.Message(arbitration_id=d.tpdo_id, data=bytes(8), is_extended_id=True), 0.0)
    r = Reading()
    d.update(r, frozenset({"drive"}), 0.0)
    assert "a second master on RPDO1 0x201" in r.alarm
    assert d.stats()["frames_rejected"] == {"wrong_length": 1, "wrong_format": 1}


@pytest.mark.parametrize("toml, field", [
    ("[device]\ndrive = \"cia402\"\n", "device.sync.enabled"),
    ("[device]\ndrive = \"cia402\"\n[device.sync]\nenabled = true\n[device.cia402]\nnode_id = 0\n", "node_id"),
    ("[device.cia402]\nheartbeat_ms = 300\n", "heartbeat_timeout_ms"),
    ("[device.cia402]\ncurrent_sign = 2\n", "current_sign"),
    ("[device]\ndrive = \"nosuch\"\n", "device.drive"),
    ("[device]\nsway_sensor = \"cia402\"\n", "cannot serve as sway_sensor"),
])
def test_bad_device_settings_are_refused_at_load(tmp_path, toml, field):
    from controller.errors import ConfigError
    p = tmp_path / "c.toml"
    p.write_text(toml)
    with pytest.raises(ConfigError, match=field):
        load_config(p)


def test_an_emcy_error_reset_keeps_the_faults_name():
    d, _ = drive()
    tpdo(d, 0x0008, 0)
    d.handle(can.Message(arbitration_id=d.emcy_id, data=struct.pack("<HB5s", 0x2310, 1, b""), is_extended_id=False), 0.0)
    d.handle(can.Message(arbitration_id=d.emcy_id, data=struct.pack("<HB5s", 0x0000, 0, b""), is_extended_id=False), 0.0)
    r = Reading()
    d.update(r, frozenset({"drive"}), 0.0)
    assert r.fault == "EMCY 0x2310 (continuous over-current)"


@pytest.mark.parametrize("state", [s for s in State if s is not State.OPERATION_ENABLED])
def test_no_torque_is_sent_outside_operation_enabled(state):
    d, bus = drive()
    d.statusword = p402.STATUSWORD[state] | p402.SW_REMOTE
    d.command(DriveCommand(12.0, enable=True), 0)
    assert struct.unpack("<Hh", bus.frames[-1].data)[1] == 0


def test_position_offset_and_sign_and_current_sign_follow_the_toml(tmp_path):
    toml = tmp_path / "lab.toml"
    toml.write_text(open(LAB).read().replace("position_sign = 1", "position_sign = -1")
                    .replace("position_offset = 0", "position_offset = 1000")
                    .replace("current_sign = 1", "current_sign = -1")
                    .replace('file = "lab_psd.dbc"', f'file = "{Path(LAB).parent / "lab_psd.dbc"}"'))
    exp = load_config(toml)
    bus = Sent()
    d = Cia402Drive(exp, Port(bus))
    tpdo(d, 0x0027, 1000 - 819200 // 4, 100)        # a quarter turn the positive way: position actual decreases
    r = Reading()
    d.update(r, frozenset({"drive"}), 0.0)
    assert r.crank_angle.value == pytest.approx(math.pi / 2)
    assert r.measured_current == pytest.approx(-3.0)     # 100 per mille of 30 A, sign flipped
    d.statusword = 0x0237
    d.command(DriveCommand(12.0, enable=True), 0)
    assert struct.unpack("<Hh", bus.frames[-1].data) == (int(Cw.ENABLE_OPERATION), -400)
