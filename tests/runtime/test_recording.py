"""Recording pieces without processes: streamed CSVs, a full disk, the bus log's completeness,
own loop-backs and timestamps, run folders."""
import os
import threading
import time

import can
import numpy as np
import pytest

from controller.errors import ConfigError
from runtime.row import TIMING_COLUMNS
from runtime.recording import BusLog, CsvStream, TappedBus
from hil.offline.report import read_csv
from hil.process.session import make_run_dir
from runtime.row import COLUMNS


class FakeProc:
    def __init__(self, n):
        self.rows = np.arange(n * len(COLUMNS), dtype=float).reshape(n, len(COLUMNS))
        self.timing = np.full((n, len(TIMING_COLUMNS)), np.nan)
        self.timing[:, 0] = np.arange(n)
        self.cycles = 0
        self.recording_error = None


def test_csv_rows_are_on_disk_while_the_run_goes_and_complete_at_close(tmp_path):
    proc = FakeProc(1000)
    s = CsvStream(tmp_path, COLUMNS, TIMING_COLUMNS, 1000, period=0.02, timing_lag=10).start(proc)
    proc.cycles = 400
    time.sleep(0.2)
    mid = read_csv(tmp_path / "timeseries.csv")
    assert len(mid["time"]) == 400 and np.array_equal(mid["time"], proc.rows[:400, 0])   # before close
    assert len(read_csv(tmp_path / "timing.csv")["cycle"]) == 390                        # trails by the lag
    proc.cycles = 1000
    st = s.close()
    assert st == {"rows": 1000, "timing_rows": 1000, "complete": True, "error": None}
    assert np.array_equal(read_csv(tmp_path / "timeseries.csv")["current_cmd"], proc.rows[:, -1])


@pytest.mark.skipif(not os.path.exists("/dev/full"), reason="needs /dev/full")
def test_a_file_that_cannot_be_written_is_refused_at_start_and_a_write_failing_mid_run_stops_the_run(tmp_path):
    os.symlink("/dev/full", tmp_path / "timeseries.csv")      # every write: ENOSPC
    proc = FakeProc(100)
    with pytest.raises(OSError, match="No space left"):      # the header cannot even be flushed
        CsvStream(tmp_path, COLUMNS, TIMING_COLUMNS, 100)
    os.unlink(tmp_path / "timeseries.csv")
    os.mkfifo(tmp_path / "timeseries.csv")                    # a reader that takes the header, then goes
    def reader():
        with open(tmp_path / "timeseries.csv") as f:
            f.readline()
    t = threading.Thread(target=reader)
    t.start()
    s = CsvStream(tmp_path, COLUMNS, TIMING_COLUMNS, 100, period=0.01)
    t.join(10)
    s.start(proc)
    proc.cycles = 50
    time.sleep(0.5)
    assert proc.recording_error and "Broken pipe" in proc.recording_error
    st = s.close()
    assert not st["complete"] and "Broken pipe" in st["error"]


def test_bus_log_is_complete_only_when_nothing_was_dropped(tmp_path):
    log = BusLog(tmp_path / "bus.log")
    for i in range(100):
        log.offer(can.Message(arbitration_id=i, data=b"\x01", is_extended_id=False, timestamp=1.0 + i))
    st = log.close()
    assert st["complete"] and st["frames_written"] == 100
    assert len(list(can.LogReader(str(tmp_path / "bus.log")))) == 100
    log = BusLog(tmp_path / "bus2.log", capacity=0)        # nothing fits: every frame dropped
    log.offer(can.Message(arbitration_id=1, data=b"", is_extended_id=False))
    st = log.close()
    assert not st["complete"] and st["dropped"] == 1


def test_tapped_bus_logs_each_sent_frame_once_and_keeps_time_monotonic(tmp_path):
    bus = can.Bus(interface="virtual", channel="tap", receive_own_messages=True)   # loops back, as udp_multicast
    other = can.Bus(interface="virtual", channel="tap")
    log = BusLog(tmp_path / "bus.log")
    tap = TappedBus(bus, log)
    try:
        for i in range(20):
            tap.send(can.Message(arbitration_id=0x110, data=bytes([i]), is_extended_id=False))
        other.send(can.Message(arbitration_id=0x120, data=b"\x07", is_extended_id=False, timestamp=1.0))  # an old stamp
        got = []
        while (m := tap.recv(0.2)) is not None:
            got.append(m)
        assert [m.arbitration_id for m in got] == [0x120] and tap.own_echoes == 20
    finally:
        log.close()
        bus.shutdown()
        other.shutdown()
    frames = list(can.LogReader(str(tmp_path / "bus.log")))
    assert [m.arbitration_id for m in frames] == [0x110] * 20 + [0x120]
    ts = [m.timestamp for m in frames]
    assert all(b >= a for a, b in zip(ts, ts[1:]))


def test_on_an_interface_that_does_not_echo_a_frame_equal_to_one_sent_is_real_and_kept(tmp_path):
    bus = can.Bus(interface="virtual", channel="tap-noecho")              # no loop-back, as crane_local
    other = can.Bus(interface="virtual", channel="tap-noecho")
    log = BusLog(tmp_path / "bus.log")
    tap = TappedBus(bus, log)
    try:
        assert not tap.echoes
        frame = can.Message(arbitration_id=0x201, data=b"\x0f\x00\x10\x00", is_extended_id=False)
        for _ in range(3):
            tap.send(frame)
            other.send(frame)                                             # a second master replaying it
        got = []
        while (m := tap.recv(0.2)) is not None:
            got.append(m)
        assert len(got) == 3 and tap.own_echoes == 0
    finally:
        log.close()
        bus.shutdown()
        other.shutdown()
    assert len(list(can.LogReader(str(tmp_path / "bus.log")))) == 6       # 3 sent + 3 received


def test_run_folders_are_unique_and_never_reused_without_force(tmp_path):
    a = make_run_dir(tmp_path / "20261213-120000-case5", unique=True)
    b = make_run_dir(tmp_path / "20261213-120000-case5", unique=True)     # the same second
    assert a != b and b.name == "20261213-120000-case5-2" and a.is_dir() and b.is_dir()
    (a / "result.json").write_text("{}")
    with pytest.raises(ConfigError, match="--force"):
        make_run_dir(a, unique=False)
    assert make_run_dir(a, unique=False, force=True) == a
    assert make_run_dir(tmp_path / "empty", unique=False).is_dir()


@pytest.mark.skipif(not os.path.exists("/dev/full"), reason="needs /dev/full")
def test_a_failing_bus_log_stops_the_run_too(tmp_path):
    proc = FakeProc(10)
    os.symlink("/dev/full", tmp_path / "bus.log")             # opens, but every flush fails
    log = BusLog(tmp_path / "bus.log")
    s = CsvStream(tmp_path, COLUMNS, TIMING_COLUMNS, 10, period=0.01).start(proc, log)
    log.offer(can.Message(arbitration_id=1, data=b"", is_extended_id=False))
    time.sleep(0.5)
    assert proc.recording_error and proc.recording_error.startswith("writing bus.log: ")
    assert "No space left" in proc.recording_error
    s.close()
    assert not log.close()["complete"]


def test_a_killed_control_process_loses_no_completed_row_and_no_frame(tmp_path):
    """kill -9 of the process that owns the recording: its writers write out everything it had stored."""
    code = f"""
import os, signal, time, can, numpy as np
from runtime.row import TIMING_COLUMNS
from runtime.recording import BusLog, CsvStream
from runtime.row import COLUMNS
from tests.runtime.test_recording import FakeProc
proc = FakeProc(5000)
log = BusLog({str(tmp_path / "bus.log")!r})
s = CsvStream({str(tmp_path)!r}, COLUMNS, TIMING_COLUMNS, 5000, period=10.0).start(proc, log)
rows = proc.rows.copy()
proc.rows[:] = np.nan
for k in range(3000):                   # rows completed after the last count handed over (period 10 s)
    proc.rows[k] = rows[k]
    proc.cycles = k + 1
for i in range(2000):
    log.offer(can.Message(arbitration_id=0x100 + i % 7, data=bytes([i % 256]), is_extended_id=False, timestamp=1.0 + i))
os.kill(os.getpid(), signal.SIGKILL)
"""
    import subprocess
    import sys
    r = subprocess.run([sys.executable, "-c", code], cwd=os.getcwd(), timeout=60)
    assert r.returncode == -9
    deadline = time.monotonic() + 20
    expect = FakeProc(5000).rows[:3000]
    while time.monotonic() < deadline:          # the writers finish on their own, after the parent's death
        try:
            got = read_csv(tmp_path / "timeseries.csv")
            frames = list(can.LogReader(str(tmp_path / "bus.log")))
        except Exception:
            got, frames = None, []
        if got is not None and len(got["time"]) == 3000 and len(frames) == 2000:
            break
        time.sleep(0.2)
    assert np.array_equal(got["time"], expect[:, 0]) and np.array_equal(got["current_cmd"], expect[:, -1])
    assert [m.arbitration_id for m in frames] == [0x100 + i % 7 for i in range(2000)]
    assert [bytes(m.data) for m in frames] == [bytes([i % 256]) for i in range(2000)]


def test_bus_log_on_disk_is_whole_lines_while_the_run_goes(tmp_path):
    """What a kill -9 would leave: every frame offered so far, in whole lines LogReader reads."""
    log = BusLog(tmp_path / "bus.log")
    try:
        for i in range(500):
            log.offer(can.Message(arbitration_id=0x120, data=bytes(8), is_extended_id=False, timestamp=1.0 + i))
        time.sleep(0.2)                                     # no close: as the process is when killed
        text = (tmp_path / "bus.log").read_text()
        assert text.endswith("\n")
        assert len(list(can.LogReader(str(tmp_path / "bus.log")))) == 500
    finally:
        log.close()


@pytest.mark.parametrize("name", ["bus.log", "bus.asc", "bus.blf", "bus.trc", "bus.log.gz"])
def test_the_bus_log_is_written_in_the_format_its_extension_names_and_reads_back_whole(tmp_path, name):
    log = BusLog(tmp_path / name, channel="can0")
    sent = [can.Message(timestamp=1000.0 + k * 1e-3, arbitration_id=0x120 + k % 3, data=bytes([k % 256] * 8),
                        is_extended_id=False) for k in range(500)]
    for m in sent:
        log.offer(m)
    st = log.close()
    assert st["complete"] and st["frames_written"] == 500 and st["file"] == name
    back = list(can.LogReader(str(tmp_path / name)))
    assert [(m.arbitration_id, bytes(m.data)) for m in back] == [(m.arbitration_id, bytes(m.data)) for m in sent]


def test_recording_format_is_validated_naming_the_setting(tmp_path):
    from hil.config import load_config
    p = tmp_path / "r.toml"
    for bad in ("bus.pcap", "../bus.log", ""):
        p.write_text(f'[recording]\nbus_log = "{bad}"\n')
        with pytest.raises(ConfigError, match="recording.bus_log"):
            load_config(p)
    p.write_text('[recording]\nbus_log = "bus.blf"\n')
    assert load_config(p).recording.bus_log == "bus.blf"


def test_a_bus_log_frame_dropped_for_a_full_ring_stops_the_run(tmp_path):
    """Nothing fits in the ring (capacity 0): the first frame is dropped, and the run must learn of
    it from the monitor within its period, not only from bus.log's summary at the end."""
    proc = FakeProc(10)
    log = BusLog(tmp_path / "bus.log", capacity=0)
    s = CsvStream(tmp_path, COLUMNS, TIMING_COLUMNS, 10, period=0.01).start(proc, log)
    log.offer(can.Message(arbitration_id=1, data=b"", is_extended_id=False))
    end = time.monotonic() + 5.0
    while proc.recording_error is None and time.monotonic() < end:
        time.sleep(0.01)
    s.close()
    log.close()
    assert proc.recording_error is not None and "1 frame(s) dropped" in proc.recording_error, proc.recording_error


def test_the_csvs_are_complete_only_when_every_cycle_has_its_row(tmp_path):
    """The loop counted more cycles than the writer could cover (its buffer holds 10 rows): 10 rows
    on disk, no write error, and still not complete."""
    proc = FakeProc(10)
    s = CsvStream(tmp_path, COLUMNS, TIMING_COLUMNS, 10, period=0.01).start(proc)
    proc.cycles = 12
    st = s.close()
    assert st["rows"] == 10 and st["error"] is None
    assert st["complete"] is False
