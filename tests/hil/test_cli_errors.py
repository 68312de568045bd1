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
    (["rig", "--watchdog-ms", "inf"], "watchdog_ms = inf"),
    (["rig", "--inject-fault-at", "-1"], "--inject-fault-at = -1.0"),
    (["rig", "--inject-fault-at", "nan"], "--inject-fault-at = nan"),
    (["rig", "-i", "crane_local", "-c", "bad chan/x"], "channel 'bad chan/x'"),
    (["control", "--duration", "nan"], "duration = nan"),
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
