"""Bring-up against the virtual rig: `hil control --dry-run` never enables the drive and shows the
decoded values; `hil scan` lists the bus without sending."""
import re
import struct
import threading
import time

import pytest

from drivers.bus import open_bus
from drivers.cia402.profile import Cw, command_of
from drivers.protocol_v1.codec import DriveFlags, ProtocolConfig
from tests.hil.process.test_lab_rig import SLOW_OK
from tests.hil.process.test_control import TOLERANT, write


class Sniffer:
    """A second node on the bus that records every frame it sees."""

    def __init__(self, cfg):
        self.bus = open_bus(cfg)
        sock = getattr(self.bus, "socket", None)
        if sock is not None:              # SocketCAN: room for seconds of frames while this process waits for a CPU
            import socket
            try:
                sock.setsockopt(socket.SOL_SOCKET, getattr(socket, "SO_RCVBUFFORCE", 33), 1 << 24)
            except OSError:
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 24)
        self.frames, self._stop = [], threading.Event()
        self.t = threading.Thread(target=self._run, daemon=True)
        self.t.start()

    def _run(self):
        while not self._stop.is_set():
            m = self.bus.recv(0.05)
            if m is not None:
                self.frames.append(m)

    def wait_for(self, pred, timeout: float) -> None:
        """Until a frame matching `pred` was seen (the rig is up and talking)."""
        end = time.monotonic() + timeout
        while not any(pred(m) for m in list(self.frames)):
            assert time.monotonic() < end, "the rig never started talking"
            time.sleep(0.05)

    def close(self):
        self._stop.set()
        self.t.join(5)
        self.bus.shutdown()
        return self.frames


@pytest.mark.parametrize("profile", ["protocol_v1", "lab"])
def test_dry_run_shows_the_rig_and_never_enables_the_drive(start_process, bus_args, tmp_path, profile):
    cfg = write(tmp_path, "c.toml", (SLOW_OK if profile == "lab" else "") + "\n" + TOLERANT)
    sniff = Sniffer(bus_args[1])
    rig = start_process("rig", *bus_args[0], "--config", cfg, "--no-telemetry")
    # a slow (emulated) host can take longer to start the rig than the dry run lasts
    sniff.wait_for(lambda m: m.arbitration_id in (ProtocolConfig().encoder_id, 0x701), timeout=90)
    ctl = start_process("control", *bus_args[0], "--config", cfg, "--dry-run", "--duration", "2")
    ctl.p.wait(timeout=120)
    ctl.stop()
    rig.stop()
    frames = sniff.close()
    lines = [s for s in ctl.lines if s.startswith("dry-run t=")]
    verdicts = {s.split("supervisor: ", 1)[1] for s in lines}
    assert ctl.p.returncode == 0 and lines and "objected" not in ctl.output, (verdicts, ctl.output)
    assert "supervisor: ok" in lines[-1]
    last = lines[-1]
    x = float(re.search(r"trolley_position (\S+) m", last).group(1))
    assert abs(x - 0.3) < 1e-3                                # the rig's initial position, through eq. (12)
    assert "(valid)" in last and "drive disabled" in last
    assert rig.summary()["state_at_exit"] == "DISABLED"
    if profile == "lab":
        rpdos = [struct.unpack("<Hh", m.data) for m in frames if m.arbitration_id == 0x201]
        # disable voltage (and the quick stop of the exit path), zero torque: never a step towards enabled
        assert rpdos and all(command_of(cw) in (Cw.DISABLE_VOLTAGE, Cw.QUICK_STOP) and torque == 0 for cw, torque in rpdos)
        # SYNC at the control rate: one per cycle the dry run ran (under emulation 80 SYNCs in 2 s were seen)
        cycles = int(re.search(r"dry-run: (\d+) cycles", ctl.output).group(1))
        assert cycles > 10 and sum(m.arbitration_id == 0x080 for m in frames) >= 0.9 * cycles, ctl.output
    else:
        cmds = [m for m in frames if m.arbitration_id == ProtocolConfig().drive_cmd_id]
        assert cmds and all(not m.data[2] & DriveFlags.ENABLE for m in cmds)
    print(f"FIGURE dry run {profile}: {len(lines)} lines, last: {last}")


@pytest.mark.vcan
def test_scan_lists_the_lab_rig_without_sending(start_process, bus_args, tmp_path):
    cfg = write(tmp_path, "c.toml", SLOW_OK)
    rig = start_process("rig", *bus_args[0], "--config", cfg, "--no-telemetry")
    # a dry run brings the drive up (heartbeats) and makes the nodes talk (SYNC), for the scan to see
    # (until the scan is done: under emulation starting the scan alone can take longer than a fixed dry run)
    ctl = start_process("control", *bus_args[0], "--config", cfg, "--dry-run", "--duration", "300")
    ctl.wait_line(lambda s: s.startswith("dry-run t=") and "samples 0/0" not in s, timeout=120)   # the rig talks
    scan = start_process("scan", *bus_args[0], "--config", cfg, "--duration", "2", "--json")
    scan.p.wait(timeout=120)
    ctl.stop()
    scan.stop()
    rig.stop()
    out = scan.output
    assert scan.p.returncode == 0, out
    assert "node 1 heartbeat, OPERATIONAL" in out
    # both pages of the multiplexed message, each decoded from its own last frame
    assert re.search(r"0x2A5 +\d+\.\d Hz .*PSD_CAMERA: Page=measurement.*SwayAngle=.* \| Page=diagnostics", out), out
    assert "nothing was sent" in out


def test_a_dry_run_started_beside_a_live_run_refuses_and_the_run_goes_on(start_process, bus_args, tmp_path):
    """It used to bring the drive up (NMT pre-operational, SDO), which took the live run's drive over:
    "left OPERATIONAL", the drive keeping torque ~47 ms (issue 18.7)."""
    cfg = write(tmp_path, "c.toml", SLOW_OK + "\n[trajectory]\nduration = 40.0\n")
    rig = start_process("rig", *bus_args[0], "--lockstep", "--config", cfg, "--no-telemetry")
    live = start_process("control", *bus_args[0], "--lockstep", "--config", cfg, "--case", "5", "--no-telemetry",
                         "--run-dir", str(tmp_path / "live"))
    live.wait_line(lambda s: s.startswith("progress t="), timeout=300)
    dry = start_process("control", *bus_args[0], "--config", cfg, "--dry-run", "--duration", "2", "--no-telemetry")
    dry.p.wait(timeout=120)
    still_running = live.p.poll() is None
    live.p.wait(timeout=1200)
    live.stop()
    dry.stop()
    rig.stop()
    assert dry.p.returncode == 2 and "another master is running this rig: 0x080" in dry.output, dry.output
    assert live.p.returncode == 0, live.output       # not taken over ("left OPERATIONAL", exit 3)
    assert still_running, "the live run ended before the dry run had started: make it longer"
