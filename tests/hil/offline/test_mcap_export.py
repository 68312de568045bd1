"""`hil export --mcap`: a real run over the bus, read back with the mcap reader."""
import json

import can
import numpy as np
import pytest

from hil.offline.report import read_csv
from tests.hil.process.test_control import run_pair, write

mcap_reader = pytest.importorskip("mcap.reader")


def test_every_cycle_and_every_frame_of_a_run_are_in_its_mcap_with_units(start_process, host_bus_args, tmp_path):
    cfg = write(tmp_path, "c.toml", "[trajectory]\nduration = 6.0\n")
    ctl, _ = run_pair(start_process, [host_bus_args[0]], tmp_path, "r", config=cfg)
    assert ctl.p.returncode == 0, ctl.output
    run = tmp_path / "r"
    exp = start_process("export", str(run), "--mcap")
    exp.p.wait(timeout=120)
    assert exp.p.returncode == 0, exp.stop()
    rows = read_csv(run / "timeseries.csv")
    frames = [m for m in can.LogReader(str(run / "bus.log")) if not m.is_error_frame]
    got: dict[str, list] = {}
    schemas = {}
    with open(run / "run.mcap", "rb") as f:
        reader = mcap_reader.make_reader(f)
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            got.setdefault(channel.topic, []).append((message.log_time, json.loads(message.data)))
            schemas[channel.topic] = json.loads(schema.data)
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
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
    # rows and frames share the wall clock: the run's frames lie around its cycles
    t_rows = [t for t, _ in got["/crane/row"]]
    t_cmds = [t for t, m in got["/can/raw"] if m["id"] == 0x110]
    assert abs(t_cmds[-1] - t_rows[-1]) < 5e9
    assert "[trajectory]" in meta["config"]["toml"] and json.loads(meta["run_info"]["versions"])["python-can"]
    assert json.loads(meta["result"]["complete"]) is True


def test_recording_mcap_writes_it_when_the_run_ends(start_process, host_bus_args, tmp_path):
    cfg = write(tmp_path, "c.toml", "[trajectory]\nduration = 6.0\n[recording]\nmcap = true\n")
    ctl, _ = run_pair(start_process, [host_bus_args[0]], tmp_path, "r", config=cfg)
    assert ctl.p.returncode == 0 and "mcap: " in ctl.output, ctl.output
    with open(tmp_path / "r" / "run.mcap", "rb") as f:
        n = sum(ch.topic == "/crane/row" for _, ch, _ in mcap_reader.make_reader(f).iter_messages())
    assert n == 6001
