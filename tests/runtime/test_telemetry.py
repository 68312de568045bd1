"""Live telemetry end to end: a plain zenoh subscriber in its own process decodes every message per
docs/telemetry.md, and what it got matches the run's recording. Runs in the private netns (loopback)."""
import itertools
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from hil.config import load_config
from hil.offline.report import read_csv
from tests.conftest import progress_time

PROBE = Path(__file__).with_name("zenoh_probe.py")
_ports = itertools.count(17400 + (os.getpid() % 300) * 6, 3)


@pytest.fixture
def probe(tmp_path):
    procs = []

    def start(connect: str = "", query: str | None = None, listen: str = ""):
        out = tmp_path / f"probe{len(procs)}.jsonl"
        argv = [sys.executable, str(PROBE), "--connect", connect, "--listen", listen, "--out", str(out)]
        if query:
            argv += ["--query", query]
        p = subprocess.Popen(argv, stdout=subprocess.PIPE, text=True)
        assert p.stdout.readline().strip() == "ready"
        procs.append(p)
        return p, out

    yield start
    for p in procs:
        if p.poll() is None:
            p.kill()
        p.wait()


def records(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def wait_for_record(path: Path, pred, timeout: float) -> dict:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if path.exists():
            for r in records(path):
                if pred(r):
                    return r
        time.sleep(0.1)
    raise AssertionError(f"no such record in {path} within {timeout} s")


def zenoh_args(ctl_port: int, rig_port: int, rig_name: str = "crane1") -> tuple[list, list]:
    common = ["--rig-name", rig_name]
    return (["--zenoh-listen", f"tcp/127.0.0.1:{ctl_port}", *common],
            ["--zenoh-listen", f"tcp/127.0.0.1:{rig_port}", *common])


def test_plain_subscriber_gets_every_cycle_in_order_matching_the_recording(start_process, host_bus_args, tmp_path, probe):
    bus_args = host_bus_args
    port = next(_ports)
    # the subscriber listens and both processes connect to it: connected before their first message
    ctl_z = rig_z = ["--zenoh-listen", "", "--zenoh-connect", f"tcp/127.0.0.1:{port}"]
    cfg = tmp_path / "short.toml"
    cfg.write_text("[trajectory]\nduration = 6.0\n")
    p, out = probe(listen=f"tcp/127.0.0.1:{port}", query="hil/crane1/**/status")
    # the controller first: it waits for the rig's frames, so the probe is connected before cycle 0
    # case 2 (SMC without filter) sits at the 30 A limit much of the time: the saturated flag is exercised
    ctl = start_process("control", *bus_args[0], "--lockstep", "--case", "2", "--config", str(cfg),
                        "--run-dir", str(tmp_path / "run"), *ctl_z)
    wait_for_record(out, lambda r: r["type"] == "liveliness" and r["key"] == "hil/crane1/alive/control"
                    and "PUT" in r["kind"], timeout=60)
    wait_for_record(out, lambda r: r["type"] == "reply" and r["payload"].get("process") == "control"
                    and r["payload"].get("state") == "WAIT_SENSORS", timeout=30)
    rig = start_process("rig", *bus_args[0], "--lockstep", "--config", str(cfg), *rig_z)
    wait_for_record(out, lambda r: r["type"] == "reply" and r["payload"].get("process") == "rig", timeout=60)
    ctl.p.wait(timeout=300)
    ctl.stop()
    assert ctl.p.returncode == 0, ctl.output
    rig.stop()
    wait_for_record(out, lambda r: r["type"] == "liveliness" and r["key"] == "hil/crane1/alive/rig"
                    and "DELETE" in r["kind"], timeout=30)
    p.send_signal(signal.SIGTERM)
    p.wait(timeout=30)
    recs = records(out)

    tele = [r["payload"] for r in recs if r["type"] == "sample" and r["key"] == "hil/crane1/telemetry"]
    cols = tele[0]["columns"]
    rows = [row for msg in tele for row in msg["rows"]]
    cycles = [row[cols.index("cycle")] for row in rows]
    assert cycles == list(range(6001))                      # every cycle, in order, none twice
    data = read_csv(tmp_path / "run" / "timeseries.csv")
    for col in ("time", "trolley_position", "sway_angle", "sliding", "disturbance_estimate", "current_cmd"):
        got = np.array([row[cols.index(col)] for row in rows])
        assert np.array_equal(got, data[col]), col           # JSON keeps every bit of a float
    sat = np.array([row[cols.index("saturated")] for row in rows])
    limit = load_config().controller.current_limit
    assert np.array_equal(sat, np.abs(data["current_cmd"]) >= limit - 1e-9) and sat.any() and not sat.all()

    res = json.loads((tmp_path / "run" / "result.json").read_text())
    assert res["telemetry"]["rows_published"] == 6001 and res["telemetry"]["dropped"] == 0
    assert res["telemetry"]["error"] is None        # the status was asked before the loop existed: no error

    events = [r["payload"] for r in recs if r["type"] == "sample" and r["key"] == "hil/crane1/events"]
    states = [e["text"] for e in events if e["process"] == "control" and e["kind"] == "state"]
    assert states[-3:] == ["RUNNING", "DISABLING", "DONE"]
    rig_states = [e["text"] for e in events if e["process"] == "rig" and e["kind"] == "drive_state"]
    assert rig_states == ["ENABLED", "DISABLED"]
    timing = [r["payload"] for r in recs if r["type"] == "sample" and r["key"] == "hil/crane1/timing"]
    assert len(timing) == 6 and timing[-1]["cycle"] == 5999  # one per 1000 cycles (1 s of experiment)
    rig_state = [r["payload"] for r in recs if r["type"] == "sample" and r["key"] == "hil/crane1/rig/state"]
    assert rig_state and max(s["trolley_position"] for s in rig_state) > 1.0
    # the rig's ground truth is the plant's sway angle: the PSD sample the controller used at that time
    by_time = {round(t, 6): k for k, t in enumerate(data["time"])}
    pairs = [(s["sway_angle"], data["sway_angle"][by_time[round(s["t"], 6)]]) for s in rig_state
             if round(s["t"], 6) in by_time]
    assert len(pairs) > 10 and max(abs(a - b) for a, b in pairs) < 2e-6       # PSD quantum 1 urad
    assert max(abs(s["sway_angle"]) for s in rig_state) > 1e-3 and \
        max(abs(s["sway_angle"] - s["crank_angle"]) for s in rig_state) > 0.1

    keyed = {(r["key"], r["payload"].get("process")) for r in recs if r["type"] == "reply"}
    assert keyed == {("hil/crane1/status", "control"), ("hil/crane1/rig/status", "rig")}   # each on its own key
    replies = [r["payload"] for r in recs if r["type"] == "reply"]
    ctl_replies = [r for r in replies if r.get("process") == "control" and "config" in r]
    # answered while waiting for the rig (the test held the rig back until it did)
    assert any(r["state"] == "WAIT_SENSORS" for r in ctl_replies)
    assert ctl_replies[0]["config"]["control_rate_hz"] == 1000.0 and ctl_replies[0]["case"] == 2
    live = [(r["key"], "PUT" in r["kind"]) for r in recs if r["type"] == "liveliness"]
    for proc in ("control", "rig"):
        key = f"hil/crane1/alive/{proc}"
        assert (key, True) in live and (key, False) in live   # appeared and vanished


def test_frozen_or_killed_subscriber_does_not_disturb_the_loop(start_process, host_bus_args, tmp_path, probe):
    bus_args = host_bus_args
    cp, rp = next(_ports), next(_ports)
    ctl_z, rig_z = zenoh_args(cp, rp)
    cfg = tmp_path / "rt.toml"
    cfg.write_text("[safety]\nsensor_timeout_periods = 250.0\n[trajectory]\nduration = 8.0\n")
    p, out = probe(f"tcp/127.0.0.1:{cp}")
    rig = start_process("rig", *bus_args[0], "--config", str(cfg), "--watchdog-ms", "300", *rig_z)
    ctl = start_process("control", *bus_args[0], "--case", "5", "--config", str(cfg), "--run-dir",
                        str(tmp_path / "run"), *ctl_z)
    wait_for_record(out, lambda r: r["type"] == "sample" and r["key"] == "hil/crane1/telemetry", timeout=30)
    p.send_signal(signal.SIGSTOP)                   # a subscriber that stops reading
    ctl.wait_line(lambda s: (progress_time(s) or 0) >= 4.0, timeout=60)
    p.kill()                                        # and one that vanishes
    ctl.p.wait(timeout=60)
    ctl.stop()
    rig.stop()
    assert ctl.p.returncode == 0, ctl.output
    res = json.loads((tmp_path / "run" / "result.json").read_text())
    assert res["complete"] and res["telemetry"]["active"]
    # The publisher never blocks the cycle: what it could not hand to Zenoh is counted; a loop
    # held up by it would stall for the whole freeze (here seconds) and fault the rig's 300 ms
    # watchdog (the run would not complete). One that is slowed by it shows in the cycle's compute
    # time while the subscriber is frozen, against the same run once it is gone (a same-run
    # baseline: overrun counts follow the host's load, not the subscriber; hil bench compares
    # telemetry on and off).
    assert res["telemetry"]["dropped"] + res["telemetry"]["rows_published"] == res["cycles"]
    timing = read_csv(tmp_path / "run" / "timing.csv")
    k, compute = timing["cycle"], timing["compute_us"]
    frozen = float(np.nanmedian(compute[(k >= 1000) & (k < 4000)]))
    gone = float(np.nanmedian(compute[k >= 5000]))
    assert frozen < 2.0 * gone + 50.0, (frozen, gone)
    assert res["timing"]["wake_jitter_us"]["max"] < 300_000          # the rig's watchdog
    assert len(records(out)) > 0


def test_zenoh_that_cannot_start_is_reported_and_the_run_goes_on(start_process, host_bus_args, tmp_path):
    bus_args = host_bus_args
    import socket
    cfg = tmp_path / "short.toml"
    cfg.write_text("[trajectory]\nduration = 6.0\n")
    busy = socket.socket()
    busy.bind(("127.0.0.1", 0))           # Zenoh cannot listen on a port that is taken
    busy.listen()
    port = busy.getsockname()[1]
    try:
        rig = start_process("rig", *bus_args[0], "--lockstep", "--config", str(cfg), "--no-telemetry")
        ctl = start_process("control", *bus_args[0], "--lockstep", "--case", "5", "--config", str(cfg),
                            "--run-dir", str(tmp_path / "run"), "--zenoh-listen", f"tcp/127.0.0.1:{port}")
        ctl.p.wait(timeout=300)
        ctl.stop()
        rig.stop()
    finally:
        busy.close()
    assert ctl.p.returncode == 0, ctl.output
    res = json.loads((tmp_path / "run" / "result.json").read_text())
    assert res["complete"] and res["cycles"] == 6001
    assert res["telemetry"]["active"] is False and res["telemetry"]["error"]
    assert "telemetry off: Zenoh did not start" in ctl.output


def test_a_frozen_publisher_process_delays_the_exit_by_a_bounded_time(start_process, host_bus_args, tmp_path):
    """The controller's own Zenoh publisher process stops (SIGSTOP): the pipe to it fills, and at the
    end the controller waits at most Telemetry.close's timeout, kills it and writes result.json
    (the issue measured an unbounded 87 s)."""
    bus_args = host_bus_args
    cfg = tmp_path / "short.toml"
    cfg.write_text("[trajectory]\nduration = 6.0\n")
    ctl = start_process("control", *bus_args[0], "--lockstep", "--case", "5", "--config", str(cfg),
                        "--run-dir", str(tmp_path / "run"), "--no-progress",
                        "--zenoh-listen", f"tcp/127.0.0.1:{next(_ports)}")
    ctl.wait_line(lambda s: s.startswith("telemetry: Zenoh"), timeout=60)
    children = open(f"/proc/{ctl.p.pid}/task/{ctl.p.pid}/children").read().split()
    pubs = [c for c in children if b"telemetry_publisher" in Path(f"/proc/{c}/cmdline").read_bytes()]
    assert len(pubs) == 1, children                    # (the recording's writers are children too)
    os.kill(int(pubs[0]), signal.SIGSTOP)              # the publisher freezes before the run starts
    rig = start_process("rig", *bus_args[0], "--lockstep", "--config", str(cfg), "--no-telemetry")
    t0 = time.monotonic()
    ctl.wait_line(lambda s: s.startswith("control result"), timeout=120)   # printed after the close
    after_start = time.monotonic() - t0
    ctl.p.wait(timeout=30)
    rig.stop()
    assert ctl.p.returncode == 0, ctl.output
    res = json.loads((tmp_path / "run" / "result.json").read_text())
    assert res["complete"] and res["telemetry"]["close_timed_out"]
    # the run itself (lockstep) plus the bounded close (3 s to drain, 3 s after the kill), with a
    # margin for this machine; unbounded, the line would never come
    assert after_start < res["timing"]["wall_s"] + 30
