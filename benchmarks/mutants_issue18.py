"""The one-line bugs issue 18 (item 16) listed as caught by no test, applied one at a time against
the tests of the module they break: the first test that fails. Every file is restored afterwards.
Prints a markdown table; exit 1 if a mutant survives.

    ../shared/tools/netns-run .venv/bin/python benchmarks/mutants_issue18.py
"""
from mutants import run

SUP, V1DEV, CODEC = "hil/process/supervisor.py", "drivers/protocol_v1/device.py", "drivers/protocol_v1/codec.py"
LB, DRIVE, RIG = "drivers/localbus.py", "virtual_rig/drive.py", "virtual_rig/process.py"
REC, WRITER, TEL, MET = "runtime/recording.py", "runtime/recording_writer.py", "runtime/telemetry.py", "hil/offline/metrics.py"

T_SUP = ["tests/hil/process/test_supervisor_pure.py", "tests/hil/process/test_supervisor.py"]
T_V1 = ["tests/drivers/test_protocol.py", "tests/drivers/test_device.py", "tests/hil/process/test_supervisor.py"]
T_LB = ["tests/drivers/test_localbus.py", "tests/virtual_rig/test_bus_isolation.py"]
T_DRIVE = ["tests/virtual_rig/test_drive.py"]
T_RIG = ["tests/virtual_rig/test_rig_sync_timing.py"]
T_REC = ["tests/runtime/test_recording.py"]
T_TEL = ["tests/runtime/test_telemetry.py", "tests/hil/test_watch.py"]
T_MET = ["tests/hil/offline/test_metrics.py"]

MUTANTS = [
    ("supervisor: the encoder jump check one-sided", SUP, "dx = abs(x - prev[1])", "dx = x - prev[1]", T_SUP),
    ("supervisor: the lost-frame allowance off by one", SUP, "frames = max(smp.seq - prev_seq, 1)",
     "frames = max(smp.seq - prev_seq + 1, 1)", T_SUP),
    ("protocol v1: a RIG_STATUS FAULT alone ignored", V1DEV,
     "elif enc.status & EncoderStatus.FAULT or (st is not None and st.state == RigState.FAULT):",
     "elif enc.status & EncoderStatus.FAULT:", T_V1),
    ("protocol v1: a non-zero reserved byte in DRIVE_CMD accepted", CODEC, "if flags & ~0x07 or reserved:",
     "if flags & ~0x07:", T_V1),
    ("localbus: group permission bits allowed", LB, "if st.st_mode & 0o077:", "if st.st_mode & 0o007:", T_LB),
    ("localbus: a datagram with a wrong magic accepted", LB, "if (magic != _MAGIC or version != _VERSION",
     "if (version != _VERSION", T_LB),
    ("drive: the quick-stop ramp's current sign flipped", DRIVE, "i = -self.cfg.quick_stop_gain * crank_rate",
     "i = self.cfg.quick_stop_gain * crank_rate", T_DRIVE),
    ("drive: the ramp time never advancing", DRIVE,
     "i = -self.cfg.quick_stop_gain * crank_rate\n                self.ramp_time += dt",
     "i = -self.cfg.quick_stop_gain * crank_rate", T_DRIVE),
    ("drive: any stop arming the next ENABLE without an edge", DRIVE,
     "            self.armed = not flags & DriveFlags.ENABLE\n            return\n        if self.state == RigState.DISABLED:",
     "            self.armed = True\n            return\n        if self.state == RigState.DISABLED:", T_DRIVE),
    ("drive: the current clamp one-sided", DRIVE, "i = max(-lim, min(lim, i))", "i = min(lim, i)", T_DRIVE),
    ("drive: the end-stop fault dropped", DRIVE, "            self.fault(FaultCode.TRAVEL_END_STOP)\n        lim",
     "            pass\n        lim", T_DRIVE),
    ("rig: the plant stepping before the first ENABLE", RIG, "if k > 0 and self.t_enable is not None:", "if k > 0:",
     T_RIG),
    ("recording: the last CSV row dropped", WRITER, "done = min(self.n, self.sl[CYCLES])",
     "done = min(self.n, self.sl[CYCLES]) - (1 if final else 0)", T_REC),
    ("recording: a telemetry column carrying another quantity", TEL, "rows.extend(row)",
     "rows.extend(row[:1] + row[2:3] + row[1:2] + row[3:])", T_TEL),
    ("recording: dropped bus-log frames not reported", REC, "if log.errors or log.dropped:", "if log.errors:", T_REC),
    ("recording: `complete` true with rows missing", REC,
     '"complete": self.error is None and end["rows"] == self.proc.cycles', '"complete": self.error is None', T_REC),
    ("metrics: the settling band one-sided", MET, "np.abs(th[after]) > cfg.settle_band_deg",
     "th[after] > cfg.settle_band_deg", T_MET),
    ("metrics: the chatter low-pass starting at 0", MET, "        y = ia[0]\n", "        y = 0.0\n", T_MET),
]


def main() -> int:
    return run(MUTANTS)


if __name__ == "__main__":
    raise SystemExit(main())
