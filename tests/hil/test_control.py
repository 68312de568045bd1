"""End to end over the bus: `hil control --lockstep` against `hil rig --lockstep`."""
import json

import numpy as np
import pytest

from hil.config import load_config
from hil.report import read_csv
from hil.simulate import run_offline


def lockstep_case(start_process, bus_args, tmp_path, case, tag):
    rig = start_process("rig", *bus_args[0], "--lockstep")
    ctl = start_process("control", *bus_args[0], "--lockstep", "--case", str(case), "--run-dir", str(tmp_path / tag))
    ctl.p.wait(timeout=1200)
    out = ctl.stop()
    rig.stop()
    assert ctl.p.returncode == 0, out
    return json.loads((tmp_path / tag / "result.json").read_text()), read_csv(tmp_path / tag / "timeseries.csv")


def test_lockstep_case5_reproduces_the_offline_simulator_exactly_and_repeatably(start_process, bus_args, tmp_path):
    res_a, data_a = lockstep_case(start_process, bus_args, tmp_path, 5, "a")
    off = run_offline(load_config(), 5)
    # Same plant, sensors, quantisation and ordering: the bus adds nothing but transport.
    # (CSV round trip keeps 17 significant digits, so equality is exact.)
    for col in ("trolley_position", "sway_angle", "current_cmd"):
        assert np.array_equal(data_a[col], off.data[col]), col
    for k, v in off.metrics.as_dict().items():
        assert res_a["metrics"][k] == pytest.approx(v, rel=1e-12, nan_ok=True)
    res_b, data_b = lockstep_case(start_process, bus_args, tmp_path, 5, "b")
    assert res_b["metrics"] == res_a["metrics"]
    assert res_a["frames_lost"] == 0 and sum(res_a["frames_rejected"].values()) == 0


def test_controller_stops_and_keeps_the_recording_when_the_rig_dies(start_process, bus_args, tmp_path):
    import time
    long_run = tmp_path / "long.toml"
    long_run.write_text("[trajectory]\nduration = 600.0\n")   # long enough to be killed mid-run
    rig = start_process("rig", *bus_args[0], "--lockstep")
    ctl = start_process("control", *bus_args[0], "--lockstep", "--case", "5", "--run-dir", str(tmp_path / "k"),
                        "--config", str(long_run))
    # let it run a while, then kill the rig
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and not (tmp_path / "k").exists():
        time.sleep(0.1)
    time.sleep(3.0)
    rig.p.kill()
    ctl.p.wait(timeout=120)
    out = ctl.stop()
    assert ctl.p.returncode == 3, out
    res = json.loads((tmp_path / "k" / "result.json").read_text())
    assert "encoder silent" in res["result"]
    data = read_csv(tmp_path / "k" / "timeseries.csv")
    assert len(data["time"]) == res["cycles"] > 10
    assert not np.isnan(data["current_cmd"]).any()
