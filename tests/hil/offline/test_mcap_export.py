"""`hil export --mcap`: a real run over the bus, read back with the mcap reader."""
import datetime
import json
import time

import numpy as np
import pytest

from hil.offline.report import read_csv
from runtime.recording import read_bus_log
from tests.conftest import progress_time
from tests.hil.process.test_control import RIG_WATCHDOG, TOLERANT, run_pair, write

mcap_reader = pytest.importorskip("mcap.reader")


def export(start_process, run):
    exp = start_process("export", str(run), "--mcap")
    exp.p.wait(timeout=120)
    assert exp.p.returncode == 0, exp.stop()
    got: dict[str, list] = {}
    schemas = {}
    with open(run / "run.mcap", "rb") as f:
        reader = mcap_reader.make_reader(f)
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            got.setdefault(channel.topic, []).append((message.log_time, json.loads(message.data)))
            schemas[channel.topic] = json.loads(schema.data)
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
    return got, schemas, meta


def first_command_of_each_cycle(got, n_rows) -> dict[int, int]:
    """cycle -> log time [ns] of the first DRIVE_CMD that carries that cycle number (its own field)."""
    out: dict[int, int] = {}
    for t, m in got["/can/DRIVE_CMD"]:
        if m["cycle"] < n_rows:              # (the enabling commands carry no cycle of the run)
            out.setdefault(m["cycle"], t)
    return out


@pytest.mark.parametrize("bus_log", ["bus.log", "bus.asc", "bus.blf"])
def test_every_cycle_and_every_frame_of_a_run_are_in_its_mcap_with_units(start_process, host_bus_args, tmp_path,
                                                                         bus_log):
    cfg = write(tmp_path, "c.toml", f"[trajectory]\nduration = 6.0\n[recording]\nbus_log = {bus_log!r}\n")
    ctl, _ = run_pair(start_process, [host_bus_args[0]], tmp_path, "r", config=cfg)
    assert ctl.p.returncode == 0, ctl.output
    run = tmp_path / "r"
    got, schemas, meta = export(start_process, run)
    rows = read_csv(run / "timeseries.csv")
    frames = [m for m in read_bus_log(run / bus_log) if not m.is_error_frame]
    cycles = [m for _, m in got["/crane/row"]]
    assert [m["cycle"] for m in cycles] == list(range(len(rows["time"])))          # every cycle, in order
    for col in ("trolley_position", "sway_angle", "current_cmd", "position_error"):
        assert np.array_equal([m[col] for m in cycles], rows[col]), col              # values exactly the CSV's
    assert schemas["/crane/row"]["properties"]["sway_angle"]["unit"] == "rad"
    assert schemas["/crane/row"]["properties"]["current_cmd"]["unit"] == "A"
    raw = [m for _, m in got["/can/raw"]]
    assert len(raw) == len(frames)                                                  # every frame
    assert [(m["id"], m["data"]) for m in raw] == [(f.arbitration_id, bytes(f.data).hex()) for f in frames]
    n_cmd = sum(f.arbitration_id == 0x110 for f in frames)
    assert len(got["/can/DRIVE_CMD"]) == n_cmd and schemas["/can/DRIVE_CMD"]["properties"]["current_cmd"]["unit"] == "A"
    # one timeline: in lockstep each cycle's command is exactly at its row's time (the wall clock runs
    # 2-5x faster than the run's own time, so a frame on its wall time would be seconds early)
    t_rows = [t for t, _ in got["/crane/row"]]
    cmds = first_command_of_each_cycle(got, len(t_rows))
    assert len(cmds) == len(t_rows)
    assert all(t == t_rows[c] for c, t in cmds.items())
    # events: the run starts before cycle 0 and ends after the last cycle (not 0.44 s early)
    events = {(m["kind"], m["text"]): t for t, m in got["/crane/event"]}
    assert events[("state", "RUNNING")] <= t_rows[0] <= t_rows[-1] <= events[("state", "DONE")]
    assert "[trajectory]" in meta["config"]["toml"] and json.loads(meta["run_info"]["versions"])["python-can"]
    assert json.loads(meta["result"]["complete"]) is True


def test_recording_mcap_writes_it_when_the_run_ends(start_process, host_bus_args, tmp_path):
    cfg = write(tmp_path, "c.toml", "[trajectory]\nduration = 6.0\n[recording]\nmcap = true\n")
    ctl, _ = run_pair(start_process, [host_bus_args[0]], tmp_path, "r", config=cfg)
    assert ctl.p.returncode == 0 and "mcap: " in ctl.output, ctl.output
    with open(tmp_path / "r" / "run.mcap", "rb") as f:
        n = sum(ch.topic == "/crane/row" for _, ch, _ in mcap_reader.make_reader(f).iter_messages())
    assert n == 6001


@pytest.mark.parametrize("ending", ["completed", "killed"])
def test_real_time_frames_lie_in_their_cycle_on_the_mcap_timeline(start_process, host_bus_args, tmp_path, ending):
    """Real time: each cycle's command is sent in its cycle, between its wake-up (the row's time + the
    cycle's lateness) and the end of its compute time (timing.csv). A killed run has no result.json:
    its anchor comes from timing.csv, not 1970."""
    bus = host_bus_args[0]
    cfg = write(tmp_path, "c.toml", "[trajectory]\nduration = 6.0\n" + TOLERANT)
    run = tmp_path / "r"
    if ending == "completed":
        ctl, _ = run_pair(start_process, [bus], tmp_path, "r", config=cfg, lockstep=False)
        assert ctl.p.returncode == 0, ctl.output
    else:
        rig = start_process("rig", *bus, "--config", cfg, *RIG_WATCHDOG)
        ctl = start_process("control", *bus, "--case", "5", "--run-dir", str(run), "--config", cfg)
        ctl.wait_line(lambda s: (progress_time(s) or 0) >= 2.0, timeout=60)
        ctl.p.kill()
        ctl.p.wait(timeout=30)
        time.sleep(0.5)                  # the writers finish what was stored
        rig.stop()
        assert not (run / "result.json").exists()
    got, _, _ = export(start_process, run)
    timing = read_csv(run / "timing.csv")
    t_rows = [t for t, _ in got["/crane/row"]]
    n = len(t_rows)
    assert n == len(read_csv(run / "timeseries.csv")["time"]) and n > 1000
    start = datetime.datetime.fromisoformat(json.loads((run / "run_info.json").read_text())["wall_clock_start"])
    assert 0 < t_rows[0] / 1e9 - start.timestamp() < 60        # after the run folder was made
    cmds = first_command_of_each_cycle(got, n)
    assert len(cmds) >= 0.95 * min(n, len(timing["cycle"]))
    late = []
    for c, t in cmds.items():
        if c >= len(timing["cycle"]):
            continue
        budget_ns = (timing["wake_jitter_us"][c] + timing["compute_us"][c]) * 1e3
        late.append((t - t_rows[c]) / 1e6)
        assert -1e6 <= t - t_rows[c] <= budget_ns + 1e6, (c, t - t_rows[c], budget_ns)
    assert np.median(late) < 1.0                                 # ms: the typical command lies within 1 ms of its row


def test_canopen_frames_are_decoded_by_the_drives_own_mapping(start_process, host_bus_args, tmp_path):
    """A CiA 402 run (examples/lab.toml): TPDO1 and RPDO1 decoded by the mapping the drive had in force,
    checked here against the standard's layout (statusword u16, position actual i32, current actual
    i16; controlword u16, target torque i16); heartbeats, SYNC on their own topics."""
    import struct
    from tests.hil.process.test_lab_rig import SLOW_OK
    cfg = write(tmp_path, "lab.toml", SLOW_OK + "\n[trajectory]\nduration = 6.0\n")
    ctl, _ = run_pair(start_process, [host_bus_args[0]], tmp_path, "r", config=cfg)
    assert ctl.p.returncode == 0, ctl.output
    run = tmp_path / "r"
    got, schemas, _ = export(start_process, run)
    frames = [m for m in read_bus_log(run / "bus.log") if not m.is_error_frame]
    tpdo = [f for f in frames if f.arbitration_id == 0x181]
    rpdo = [f for f in frames if f.arbitration_id == 0x201]
    assert len(got["/canopen/TPDO1"]) == len(tpdo) > 6000 and len(got["/canopen/RPDO1"]) == len(rpdo) > 6000
    for (_, m), f in zip(got["/canopen/TPDO1"], tpdo):
        sw, pos, cur = struct.unpack("<Hih", bytes(f.data[:8]))
        assert (m["Statusword 0x6041"], m["Position actual value 0x6064"], m["Current actual value 0x6078"]) == (sw, pos, cur)
    for (_, m), f in zip(got["/canopen/RPDO1"], rpdo):
        cw, tq = struct.unpack("<Hh", bytes(f.data[:4]))
        assert (m["Controlword 0x6040"], m["Target torque 0x6071"]) == (cw, tq)
    assert schemas["/canopen/TPDO1"]["properties"]["Position actual value 0x6064"]["unit"] == "inc"
    states = {m["state_name"] for _, m in got["/canopen/heartbeat_drive"]}
    assert "OPERATIONAL" in states and got["/canopen/heartbeat_controller"]
    assert len(got["/canopen/SYNC"]) == sum(f.arbitration_id == 0x080 for f in frames)
