"""CiA 402 (CANopen drives and motion control) as far as a torque-commanded axis needs it:
statusword decoding, controlword commands, the drive's state machine, and the objects used.
Pure: shared by the controller's backend (drivers/cia402/device.py) and the virtual rig's emulated
drive (virtual_rig/cia402_node.py), so both read the standard the same way.
"""
from __future__ import annotations

import enum


class State(enum.Enum):
    NOT_READY = "not ready to switch on"
    SWITCH_ON_DISABLED = "switch on disabled"
    READY = "ready to switch on"
    SWITCHED_ON = "switched on"
    OPERATION_ENABLED = "operation enabled"
    QUICK_STOP_ACTIVE = "quick stop active"
    FAULT_REACTION = "fault reaction active"
    FAULT = "fault"


# CiA 402's statusword table: (mask, value) of bits 0-3, 5, 6 for each state
_DECODE = ((0x4F, 0x00, State.NOT_READY), (0x4F, 0x40, State.SWITCH_ON_DISABLED), (0x6F, 0x21, State.READY),
           (0x6F, 0x23, State.SWITCHED_ON), (0x6F, 0x27, State.OPERATION_ENABLED), (0x6F, 0x07, State.QUICK_STOP_ACTIVE),
           (0x4F, 0x0F, State.FAULT_REACTION), (0x4F, 0x08, State.FAULT))


def decode_statusword(sw: int) -> State:
    for mask, value, state in _DECODE:
        if sw & mask == value:
            return state
    return State.NOT_READY


STATUSWORD = {State.NOT_READY: 0x0000, State.SWITCH_ON_DISABLED: 0x0040, State.READY: 0x0021,
              State.SWITCHED_ON: 0x0023, State.OPERATION_ENABLED: 0x0027, State.QUICK_STOP_ACTIVE: 0x0007,
              State.FAULT_REACTION: 0x000F, State.FAULT: 0x0008}
SW_VOLTAGE_ENABLED = 0x0010
SW_REMOTE = 0x0200
SW_TARGET_REACHED = 0x0400


class Cw(enum.IntEnum):
    """Controlword commands (bits 0-3 and 7)."""
    DISABLE_VOLTAGE = 0x0000
    QUICK_STOP = 0x0002
    SHUTDOWN = 0x0006
    SWITCH_ON = 0x0007
    ENABLE_OPERATION = 0x000F
    FAULT_RESET = 0x0080


def command_of(cw: int) -> Cw | None:
    """Which device control command a controlword gives (CiA 402's controlword table, bits 0-3 and
    7). Bit 7 means fault reset only as a rising edge and only in FAULT (the caller checks both);
    outside FAULT a controlword with bit 7 set gives no command at all."""
    if cw & 0x0080:
        return Cw.FAULT_RESET
    if cw & 0x0002 == 0:
        return Cw.DISABLE_VOLTAGE                    # 0xx0x: bit 1 clear, whatever else
    if cw & 0x0006 == 0x0002:
        return Cw.QUICK_STOP                         # 0x01x: bit 1 set, bit 2 clear
    if cw & 0x0007 == 0x0006:
        return Cw.SHUTDOWN                           # 0x110 (0x0006 and 0x000E)
    if cw & 0x000F == 0x0007:
        return Cw.SWITCH_ON
    if cw & 0x000F == 0x000F:
        return Cw.ENABLE_OPERATION
    return None


# Quick stop option codes (0x605A): which ramp, and whether the drive then leaves QUICK STOP ACTIVE
# by itself (transition 12 after the stop: codes 1-4) or stays there (codes 5-8, where transition 16
# back to OPERATION ENABLED is allowed). Code 0 cuts power at once (the axis coasts).
QS_SLOW_DOWN_RAMP, QS_QUICK_STOP_RAMP = (1, 5), (2, 6)
QS_STAY_ACTIVE = (5, 6, 7, 8)
QS_OPTION_CODES = (0, 1, 2, 3, 4, 5, 6, 7, 8)


def next_state(state: State, cw: int, prev_cw: int, quick_stop_option: int = 2) -> State:
    """The drive's transition for one controlword (CiA 402 transitions 2-12, 15, 16). Transitions
    the drive takes by itself are not here: 13 (a fault: to FAULT REACTION ACTIVE), 14 (the fault
    reaction done: to FAULT), 12 after a quick stop with option codes 1-4 has stopped the axis."""
    cmd = command_of(cw)
    if state is State.FAULT_REACTION:
        return state                                                          # no command is taken
    if state is State.FAULT:
        if cmd is Cw.FAULT_RESET and not prev_cw & 0x0080:
            return State.SWITCH_ON_DISABLED                                   # 15, rising edge only
        return state
    if cmd is Cw.FAULT_RESET or cmd is None or state is State.NOT_READY:
        return state                             # bit 7 outside FAULT, an undefined word: nothing
    if cmd is Cw.DISABLE_VOLTAGE:
        return State.SWITCH_ON_DISABLED if state is not State.SWITCH_ON_DISABLED else state   # 7, 9, 10, 12
    if state is State.QUICK_STOP_ACTIVE:
        if cmd is Cw.ENABLE_OPERATION and quick_stop_option in QS_STAY_ACTIVE:
            return State.OPERATION_ENABLED                                    # 16
        return state
    if cmd is Cw.QUICK_STOP:
        if state is State.OPERATION_ENABLED:
            return State.QUICK_STOP_ACTIVE                                    # 11
        return State.SWITCH_ON_DISABLED if state in (State.READY, State.SWITCHED_ON) else state   # 7, 10
    if cmd is Cw.SHUTDOWN:
        return State.READY if state in (State.SWITCH_ON_DISABLED, State.READY, State.SWITCHED_ON,
                                        State.OPERATION_ENABLED) else state              # 2, 6, 8
    if cmd is Cw.SWITCH_ON:
        return {State.READY: State.SWITCHED_ON, State.OPERATION_ENABLED: State.SWITCHED_ON}.get(state, state)  # 3, 5
    if cmd is Cw.ENABLE_OPERATION:                       # 4; in READY the command's note: 3, then 4 at once
        return {State.SWITCHED_ON: State.OPERATION_ENABLED, State.READY: State.OPERATION_ENABLED}.get(state, state)
    return state


def step_towards_enabled(state: State) -> Cw:
    """The controlword that takes a drive one transition closer to OPERATION ENABLED."""
    return {State.SWITCH_ON_DISABLED: Cw.SHUTDOWN, State.READY: Cw.SWITCH_ON,
            State.SWITCHED_ON: Cw.ENABLE_OPERATION, State.OPERATION_ENABLED: Cw.ENABLE_OPERATION}.get(state, Cw.SHUTDOWN)


class Mode(enum.IntEnum):
    """Modes of operation (0x6060) used here, and their bit in supported drive modes (0x6502)."""
    PROFILE_TORQUE = 4
    CYCLIC_SYNC_TORQUE = 10

    @property
    def supported_bit(self) -> int:
        return {4: 1 << 3, 10: 1 << 9}[self.value]


def torque_permille(current: float, torque_constant: float, rated_torque: float) -> int:
    """Target torque (0x6071, int16) for a motor current [A]: per mille of the motor rated torque
    (0x6076) [N m], the torque being K_t [N m/A] times the current."""
    v = round(current * torque_constant * 1000.0 / rated_torque)
    return -32768 if v < -32768 else 32767 if v > 32767 else v


def current_of_torque_permille(permille: int, torque_constant: float, rated_torque: float) -> float:
    """The motor current [A] a per-mille torque (0x6071, 0x6077) stands for."""
    return permille * rated_torque / (1000.0 * torque_constant)


def current_of_permille(permille: int, rated_current: float) -> float:
    """The motor current [A] of a per-mille current value (0x6078, per mille of 0x6075)."""
    return permille * rated_current / 1000.0


def current_permille(current: float, rated_current: float) -> int:
    """A current [A] as per mille of rated current (0x6078, int16)."""
    v = round(current * 1000.0 / rated_current)
    return -32768 if v < -32768 else 32767 if v > 32767 else v


# Objects
CONTROLWORD, STATUSWORD_IDX = 0x6040, 0x6041
MODES_OF_OPERATION, MODES_DISPLAY = 0x6060, 0x6061
POSITION_ACTUAL, VELOCITY_ACTUAL = 0x6064, 0x606C
TARGET_TORQUE, MAX_TORQUE = 0x6071, 0x6072
MOTOR_RATED_CURRENT, MOTOR_RATED_TORQUE = 0x6075, 0x6076
TORQUE_ACTUAL, CURRENT_ACTUAL = 0x6077, 0x6078
SUPPORTED_MODES, ERROR_CODE = 0x6502, 0x603F
DEVICE_TYPE, ERROR_REGISTER, HEARTBEAT_TIME, SYNC_COB_ID = 0x1000, 0x1001, 0x1017, 0x1005
CONSUMER_HEARTBEAT = 0x1016          # sub 1..n: producer node id << 16 | consumer time [ms] (CiA 301)
ABORT_CONNECTION = 0x6007            # reaction to a lost master (heartbeat, bus-off): 0 none, 1 fault,
                                     # 2 disable voltage, 3 quick stop
QUICK_STOP_OPTION = 0x605A
MAX_CURRENT = 0x6073                 # per mille of the motor rated current
PROFILE_DECELERATION, QUICK_STOP_DECELERATION = 0x6084, 0x6085   # [velocity units / s]
TORQUE_SLOPE = 0x6087                # per mille of rated torque per second (profile torque)
INTERPOLATION_PERIOD = 0x60C2        # sub 1 value, sub 2 index: period = value * 10^index s
RPDO1_COMM, RPDO1_MAP, TPDO1_COMM, TPDO1_MAP = 0x1400, 0x1600, 0x1800, 0x1A00
ABORT_CONNECTION_OPTIONS = {0: "no action", 1: "fault", 2: "disable voltage", 3: "quick stop"}

# EMCY error codes (CiA 301 / 402) the emulation raises and the backend names
EMCY_TEXT = {0x0000: "no error", 0x1000: "generic error", 0x2310: "continuous over-current",
             0x3210: "DC link over-voltage", 0x6320: "parameter error", 0x5000: "device hardware",
             0x6010: "software reset (watchdog)",
             0x7305: "incremental sensor 1 fault", 0x8130: "life guard / heartbeat error",
             0x8250: "RPDO timeout", 0x8611: "following error", 0xFF00: "manufacturer specific",
             0x8100: "communication", 0x8140: "recovered from bus-off",
             0xFF01: "travel end stop", 0xFF02: "fault injected by the operator"}


def emcy_text(code: int) -> str:
    t = EMCY_TEXT.get(code) or EMCY_TEXT.get(code & 0xFF00) or "unknown"
    return f"EMCY 0x{code:04X} ({t})"
