"""scripts/vcan-vm fails with a clear message where it cannot run (the VM itself runs in CI's lane 2)."""
import subprocess
from pathlib import Path

SCRIPT = Path(__file__).resolve().parents[2] / "scripts" / "vcan-vm"


def test_without_a_command_it_prints_usage_and_exits_125():
    p = subprocess.run([str(SCRIPT)], capture_output=True, text=True, timeout=60)
    assert p.returncode == 125 and "usage: scripts/vcan-vm CMD" in p.stderr


def test_a_working_directory_with_spaces_is_refused_by_name(tmp_path):
    d = tmp_path / "with space"
    d.mkdir()
    p = subprocess.run([str(SCRIPT), "true"], capture_output=True, text=True, timeout=60, cwd=d)
    assert p.returncode == 125 and "must not contain spaces" in p.stderr and str(d) in p.stderr
