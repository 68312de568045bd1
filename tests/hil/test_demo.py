"""`hil demo` and `hil report` end to end: two real processes on the host bus, cleaned up always."""
import json
import os
import re
import signal

import pytest

from tests.conftest import progress_time
from tests.hil.process.test_control import clean_realtime_run

SHORT = "[safety]\nsensor_timeout_periods = 250.0\n[trajectory]\nduration = 6.0\n"


def pids(output: str) -> list[int]:
    return [int(x) for pair in re.findall(r"rig pid (\d+), control pid (\d+)", output) for x in pair]


def gone(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    return False


def demo_dir(out_root):
    (d,) = [p for p in out_root.iterdir() if p.name.endswith("-demo")]
    return d


def test_demo_runs_a_case_prints_results_and_report_reproduces_them(start_process, bus_args, tmp_path):
    cfg = tmp_path / "short.toml"
    cfg.write_text(SHORT)

    def once(tag):
        demo = start_process("demo", *bus_args[0], "--config", str(cfg), "--out", str(tmp_path / tag))
        demo.p.wait(timeout=120)
        demo.stop()
        found = list((tmp_path / tag).glob("*-demo/case5/result.json"))
        assert found, demo.output
        return demo, None, json.loads(found[0].read_text()), None

    # a host that holds the loop up for 100s of ms can swing the load out of the camera's range:
    # a true stop, of the host's making; another stop fails the test
    tag, (demo, _, res, _) = clean_realtime_run(once)
    out = demo.output
    assert demo.p.returncode == 0, out
    assert "Table II over the bus" in out and "wake-up jitter [us]" in out and "hil watch" in out
    assert "arrival window [5.4, 6] s" in out                  # the run's own window (6 s run), not nan
    assert all(gone(p) for p in pids(out))
    case_dir = demo_dir(tmp_path / tag) / "case5"
    assert res["complete"] and res["cycles"] == 6001
    rep = start_process("report", str(case_dir))
    rep.p.wait(timeout=60)
    text = rep.stop()
    assert rep.p.returncode == 0, text
    # the report recomputes the metrics from timeseries.csv: same overshoot as the run printed
    assert f"{res['metrics']['max_overshoot']:.4f}" in text
    for name in ("fig_case5.png", "fig_overlay.png"):           # Figs. 8-13, and the run over the offline one
        assert (case_dir / name).stat().st_size > 10_000, name


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_demo_ctrl_c_stops_both_processes_and_keeps_the_recording(start_process, bus_args, tmp_path, sig):
    """Also when the demo starts with SIGINT ignored, as a background job of a script does (a CI run
    lost the SIGINT that way: the demo ran to its end), and on SIGTERM."""
    cfg = tmp_path / "short.toml"
    cfg.write_text(SHORT)
    before = signal.signal(signal.SIGINT, signal.SIG_IGN)     # inherited by the demo through exec
    try:
        demo = start_process("demo", *bus_args[0], "--config", str(cfg), "--out", str(tmp_path / "runs"))
    finally:
        signal.signal(signal.SIGINT, before)
    demo.wait_line(lambda s: (progress_time("progress " + s.strip()) or 0) >= 1.0, timeout=60)
    demo.p.send_signal(sig)
    demo.p.wait(timeout=60)
    out = demo.stop()
    assert demo.p.returncode == 128 + sig, out
    assert all(gone(p) for p in pids(out)) and len(pids(out)) == 2
    res = json.loads((demo_dir(tmp_path / "runs") / "case5" / "result.json").read_text())
    assert res["result"] == "stopped by SIGINT" and res["bus_log"]["complete"]      # the demo stops it with SIGINT


def test_report_names_a_folder_that_is_not_a_run(start_process, tmp_path):
    rep = start_process("report", str(tmp_path))
    rep.p.wait(timeout=60)
    assert rep.p.returncode == 2 and "not a run folder (no result.json)" in rep.stop()


def test_two_demos_of_one_user_at_once_each_on_a_bus_of_its_own(start_process, tmp_path):
    """No -c: each demo makes its own crane_local channel. (On one channel each rig would hear two
    controllers: a second master, and both runs stop.)"""
    cfg = tmp_path / "short.toml"
    cfg.write_text(SHORT)
    demos = [start_process("demo", "-i", "crane_local", "--config", str(cfg), "--out", str(tmp_path / f"d{i}"),
                           "--no-telemetry") for i in range(2)]
    for d in demos:
        d.p.wait(timeout=300)
        d.stop()
    channels = set()
    for i, d in enumerate(demos):
        assert d.p.returncode == 0, d.output
        res = json.loads((demo_dir(tmp_path / f"d{i}") / "case5" / "result.json").read_text())
        assert res["complete"] and not any(res["frames_rejected"].values()), res["frames_rejected"]
        channels.add(res["run_info"]["channel"])
    assert len(channels) == 2 and all(c.startswith("demo-") for c in channels)
