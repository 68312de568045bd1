"""The bugs issue 17 listed as caught by no test, applied one at a time: the first test that fails.
Every file is restored afterwards. Prints a markdown table.

    ../shared/tools/netns-run .venv/bin/python benchmarks/mutants_cia402.py
"""
from mutants import run

DEV, PROFILE, DBC = "drivers/cia402/device.py", "drivers/cia402/profile.py", "drivers/dbc_sensor.py"
TESTS = ["tests/drivers", "tests/virtual_rig/test_cia402_node.py", "tests/hil/process/test_supervisor_pure.py"]
MUTANTS = [
    ("controlword 0x000E not read as shutdown", PROFILE, "if cw & 0x0007 == 0x0006:", "if cw & 0x000F == 0x0006:"),
    ("quick stop outside OPERATION ENABLED keeps the state (transition 7)", PROFILE,
     "return State.SWITCH_ON_DISABLED if state in (State.READY, State.SWITCHED_ON) else state   # 7, 10",
     "return state"),
    ("EMCY 0x0000 overwrites the fault text", DEV,
     "self.emcy = p402.emcy_text(code) if code else self.emcy", "self.emcy = p402.emcy_text(code)"),
    ("torque sent in any state", DEV,
     "            if state is State.OPERATION_ENABLED:\n                torque =",
     "            if True:\n                torque ="),
    ("TPDO1 event-driven (255)", DEV, "pdo.cob_id, pdo.trans_type, pdo.enabled = cob, 1, True",
     "pdo.cob_id, pdo.trans_type, pdo.enabled = cob, (255 if pdo is t else 1), True"),
    ("TPDO1 position and current swapped", DEV,
     "(p402.STATUSWORD_IDX, p402.POSITION_ACTUAL) + ((current,) if current else ())",
     "(p402.STATUSWORD_IDX,) + ((current,) if current else ()) + (p402.POSITION_ACTUAL,)"),
    ("position offset added", DEV, "(pos - self.c.position_offset)", "(pos + self.c.position_offset)"),
    ("current_sign not applied to the target torque", DEV, "torque = self.c.current_sign * p402.torque_permille(",
     "torque = p402.torque_permille("),
    ("DBC counter gap allows any jump", DBC, "if step > self._gap:", "if step > 10**6:"),
    ("DBC offset added", DBC, "(self.angle.value(data) - self.offset)", "(self.angle.value(data) + self.offset)"),
    ("DBC out-of-sequence raises no alarm", DBC, 'if self.rejected["stale_counter"] or self.rejected["out_of_sequence"]:',
     'if self.rejected["stale_counter"]:'),
    ("0x6076 ignored: torque per mille of rated current", DEV,
     "p402.torque_permille(cmd.current, self.c.torque_constant, self.rated_torque)",
     "p402.torque_permille(cmd.current, 1.0, self.c.rated_current)"),
    ("no consumer heartbeat configured", DEV, "        self._write(node, p402.CONSUMER_HEARTBEAT, 1, value)\n", ""),
    ("stop disables at once (no wait for the ramp)", "drivers/device.py",
     "                if self.drive.stopped():\n                    break", "                break"),
]


def main() -> int:
    return run([(*m, TESTS) for m in MUTANTS], timeout_s=600)


if __name__ == "__main__":
    raise SystemExit(main())
