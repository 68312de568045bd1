"""Bad input at the command line: `error: ...` naming the problem and exit 2, never a traceback."""
import json
import subprocess
import sys

import pytest


def hil(*argv, cwd=None):
    return subprocess.run([sys.executable, "-m", "hil.cli", *argv], capture_output=True, text=True, timeout=120,
                          cwd=cwd)


def crashed_folder(tmp_path, result_text):
    d = tmp_path / "run"
    d.mkdir()
    (d / "config.toml").write_text("")
    (d / "timeseries.csv").write_text("time,current_cmd\n0.0,1.0\n")
    if result_text is not None:
        (d / "result.json").write_text(result_text)
    return d


@pytest.mark.parametrize("argv, words", [
    (["control", "--case", "all"], "runs one case"),
    (["rig", "--watchdog-ms", "inf"], "argument --watchdog-ms: invalid watchdog in ms (1 to 10000) value: 'inf'"),
    (["rig", "--inject-fault-at", "-1"], "argument --inject-fault-at: invalid time in s"),
    (["rig", "--inject-fault-at", "nan"], "argument --inject-fault-at: invalid time in s"),
    (["rig", "-i", "crane_local", "-c", "bad chan/x"], "channel 'bad chan/x'"),
    (["control", "--duration", "nan"], "argument --duration: invalid duration in s"),
    # each of these was a traceback (issue 18.12)
    (["control", "--duration", "-5", "--dry-run"], "argument --duration: invalid duration in s"),
    (["control", "--rate", "0"], "argument --rate: invalid rate in Hz (100 to 10000)"),
    (["scan", "--duration", "nan"], "argument --duration: invalid duration"),
    (["scan", "--duration", "-5"], "argument --duration: invalid duration"),
    (["watch", "--duration", "nan"], "argument --duration: invalid duration"),
    (["watch", "--key", "hil/**/$*", "--duration", "1"], "--key 'hil/**/$*': not a Zenoh key expression"),
    (["bench", "--rates", "0"], "--rates '0': expected rates in [100, 10000] Hz"),
    (["bench", "--seconds", "nan"], "--seconds nan: must be in [6, 3600]"),
    (["foxglove", "--port", "99999"], "argument --port: invalid TCP port (1 to 65535) value: '99999'"),
    (["foxglove", "--port", "-1"], "argument --port: invalid TCP port"),
    (["foxglove", "--host", "999.1.1.1"], "argument --host: invalid IP address"),
    (["foxglove", "--mcap", "/"], "--mcap /: is a folder"),
    (["sweep", "-n", "0"], "argument -n: invalid count"),
    (["scan", "-i", "udp_multicast", "--bus-kwargs", "port=99999"], "Port config must be inside 0-65535 range"),
    (["export", "/", "--mcap", "--out", "/proc/x.mcap"], "not a run folder"),
    # each of these was a traceback or a misleading message (issue 20.4)
    (["scan", "-i", "virtual", "--duration", "1"], "interface 'virtual' is python-can's in-process bus"),
    (["scan", "-i", "vector", "--duration", "1"], "cannot open CAN bus vector"),
    (["scan", "-i", "kvaser", "--duration", "1"], "cannot open CAN bus kvaser"),
    (["scan", "-i", "socketcand", "--duration", "1"], "socketcand"),
    (["export", "/tmp", "--mcap", "--out", "/nonexistent-folder/x.mcap"], "folder /nonexistent-folder does not exist"),
    (["config", "show", "--config", "/tmp"], "is a folder; give the TOML file in it"),
    (["scan", "--dbc", "/etc/hostname", "--duration", "1"], "DBC '/etc/hostname': cannot be loaded"),
    (["scan", "--dbc", "/nonexistent.dbc", "--duration", "1"], "DBC '/nonexistent.dbc': cannot be loaded"),
])
def test_bad_arguments(argv, words):
    r = hil(*argv)
    assert r.returncode == 2 and words in r.stderr and "Traceback" not in r.stderr, r.stderr


def test_binary_config_file(tmp_path):
    p = tmp_path / "c.toml"
    p.write_bytes(bytes(range(256)))
    r = hil("config", "show", "--config", str(p))
    assert r.returncode == 2 and "not a text file" in r.stderr and "Traceback" not in r.stderr


@pytest.mark.parametrize("text, words", [(None, "did not finish"), ('{"case": 5, "res', "not a result"),
                                         (json.dumps({"case": 5}), "not a result")])
def test_report_on_a_crashed_run_folder(tmp_path, text, words):
    r = hil("report", str(crashed_folder(tmp_path, text)))
    assert r.returncode == 2 and words in r.stderr and "Traceback" not in r.stderr, r.stderr


def test_demo_on_a_bus_that_cannot_open(tmp_path):
    r = hil("demo", "-i", "socketcan", "-c", "nosuchcan9", "--case", "1", "--out", str(tmp_path))
    assert r.returncode == 2 and "cannot open CAN bus socketcan:nosuchcan9" in r.stderr, r.stderr
    assert "Traceback" not in r.stderr and not any(tmp_path.iterdir())


def test_output_folder_under_a_file(tmp_path):
    (tmp_path / "f").write_text("")
    for argv in (["simulate", "--case", "5"], ["sweep", "--case", "5", "-n", "2"], ["demo"]):
        r = hil(*argv, "--out", str(tmp_path / "f" / "x"))
        assert r.returncode == 2 and "cannot create the folder (Not a directory)" in r.stderr, r.stderr
        assert "Traceback" not in r.stderr


@pytest.mark.parametrize("text, words", [
    ("[trajectory]\nduration = 1e7", "trajectory.duration = 10000000.0: is 10000000000 cycles"),
    ("[safety]\nsensor_timeout_periods = 1e12", "is longer than 1 s at 1000 Hz"),
    ("[safety]\nmax_trolley_speed = 1e9", "safety.max_trolley_speed = 1000000000.0: must be <= 10"),
    ("[safety]\nmax_sway_rate_deg_s = 1e9", "must be <= 3600"),
    ("[safety]\nfirst_contact_timeout_s = 1e9", "must be <= 600"),
    ("[device]\ndrive = \"cia402\"\n[device.cia402]\nheartbeat_timeout_ms = 1e15", "must be <= 10000"),
])
def test_a_setting_that_would_disable_a_safety_check_is_refused(tmp_path, text, words):
    p = tmp_path / "c.toml"
    p.write_text(text + "\n")
    r = hil("config", "show", "--config", str(p))
    assert r.returncode == 2 and words in r.stderr and "Traceback" not in r.stderr, r.stderr


def test_a_bad_dbc_is_refused_before_the_run_folder_is_made(tmp_path):
    (tmp_path / "bad.dbc").write_text("BO_ this is not a DBC\n")
    (tmp_path / "c.toml").write_text('[device]\nsway_sensor = "dbc"\n[device.dbc]\nfile = "bad.dbc"\nmessage = "PSD"\n'
                                     'angle_signal = "Angle"\n')
    run = tmp_path / "run"
    r = hil("control", "--case", "5", "--config", str(tmp_path / "c.toml"), "--run-dir", str(run), "--no-telemetry")
    assert r.returncode == 2 and "not a valid DBC" in r.stderr and "Traceback" not in r.stderr, r.stderr
    assert not run.exists()


def test_an_mf4_recording_without_asammdf_names_the_extra(tmp_path):
    import importlib.util
    (tmp_path / "c.toml").write_text('[recording]\nbus_log = "bus.mf4"\n')
    r = hil("config", "show", "--config", str(tmp_path / "c.toml"))
    if importlib.util.find_spec("asammdf") is None:
        assert r.returncode == 2 and "pip install 'crane-hil[mf4]'" in r.stderr and "Traceback" not in r.stderr, r.stderr
    else:
        assert r.returncode == 0, r.stderr


def test_foxglove_on_a_busy_port_names_it(tmp_path):
    import socket
    pytest.importorskip("foxglove")
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        busy = s.getsockname()[1]
        r = hil("foxglove", "--port", str(busy), "--duration", "2", "--zenoh-connect", "tcp/127.0.0.1:1")
    assert r.returncode == 2 and f"cannot serve on ws://127.0.0.1:{busy}" in r.stderr and "Traceback" not in r.stderr, \
        r.stderr


def test_scan_json_is_alone_on_stdout(tmp_path):
    import os
    r = hil("scan", "-i", "crane_local", "-c", f"jsonalone{os.getpid()}", "--duration", "1", "--json")
    assert r.returncode == 0, r.stderr
    lines = r.stdout.splitlines()
    assert len(lines) == 1 and isinstance(json.loads(lines[0]), dict), r.stdout     # a pipe gets the JSON only
    assert "scan: listening on crane_local" in r.stderr
