"""Misconfigurations as a lab makes them, against the emulated rig: how long until the message,
what it says, and that no traceback is printed (issue 17, item 4).

Each case starts `hil rig` with one TOML (the rig as it really is) and `hil control --dry-run` (or a
run) with another (what the user wrote), on a crane_local channel of its own, and times the first
line that names the problem from the start of the controller process (Python start-up included).

    ../shared/tools/netns-run .venv/bin/python benchmarks/misconfig.py [CASE...]
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from tests.virtual_rig.cia402_harness import eds_without  # noqa: E402  (one way to make a drive lack an object)
LAB = (ROOT / "examples" / "lab.toml").read_text().replace('"lab_psd.dbc"', f'"{ROOT / "examples" / "lab_psd.dbc"}"')


def patch(text: str, *pairs: tuple[str, str]) -> str:
    for a, b in pairs:
        assert a in text, a
        text = text.replace(a, b)
    return text


# name: (the rig's TOML, the controller's TOML, what the message must contain, the controller command)
CASES = {
    "wrong node id": (LAB, patch(LAB, ("\nnode_id = 1\n", "\nnode_id = 5\n")), "node ids heard on the bus: 1", "dry-run"),
    "sensor CRC differs (sensor sends none)": (patch(LAB, ('crc_signal = "Crc"', 'crc_signal = ""')), LAB,
                                               "bad_crc", "dry-run"),
    "sensor without counter and CRC": (patch(LAB, ('counter_signal = "Counter"', 'counter_signal = ""'),
                                             ('crc_signal = "Crc"', 'crc_signal = ""')), LAB, "bad_crc", "control"),
    "sway unit rad where the DBC says deg": (LAB, patch(LAB, ('unit = "deg"', 'unit = "rad"')),
                                             "gives signal SwayAngle the unit 'deg'", "dry-run"),
    "rated torque != K_t x rated current": (LAB + "\n[drive.cia402]\nrated_torque_mNm = 1000\n", LAB,
                                            "give K_t 0.03333 N m/A", "dry-run"),
    "K_t in the TOML wrong": (LAB, patch(LAB, ("rated_current = 30.0", "rated_current = 30.0\ntorque_constant = 0.05")),
                              "device.cia402.torque_constant = 0.05", "dry-run"),
    "rated current wrong": (LAB, patch(LAB, ("rated_current = 30.0", "rated_current = 20.0")),
                            "motor rated current (0x6075) is 30000 mA", "dry-run"),
    "drive without consumer heartbeat": (None, None, "0x1016 (consumer heartbeat time", "dry-run"),
}


def one(name: str, work: Path) -> dict:
    rig_text, ctl_text, marker, mode = CASES[name]
    if rig_text is None:                                   # a drive whose EDS has no 0x1016
        eds = work / "no1016.eds"
        eds.write_text(eds_without((ROOT / "drivers" / "cia402" / "crane_drive.eds").read_text(), "1016"))
        rig_text = ctl_text = patch(LAB, ('eds = ""', f'eds = "{eds}"'))
    slug = "".join(ch if ch.isalnum() else "-" for ch in name)[:30]
    (work / f"{slug}-rig.toml").write_text(rig_text)
    (work / f"{slug}-ctl.toml").write_text(ctl_text)
    bus = ["-i", "crane_local", "-c", f"mis{os.getpid()}-{slug}"]
    py = [sys.executable, "-m", "hil.cli"]
    rig = subprocess.Popen([*py, "rig", *bus, "--config", str(work / f"{slug}-rig.toml"), "--no-telemetry"],
                           stdout=subprocess.DEVNULL, stderr=subprocess.STDOUT, text=True)
    time.sleep(3.0)                                        # the rig is up (a real drive is powered before)
    args = ["--dry-run", "--duration", "6"] if mode == "dry-run" else ["--case", "5", "--run-dir", str(work / slug)]
    t0 = time.monotonic()
    ctl = subprocess.Popen([*py, "control", *bus, "--config", str(work / f"{slug}-ctl.toml"), "--no-telemetry",
                            *args], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, bufsize=1)
    lines, found = [], []

    def read():
        for line in ctl.stdout:
            lines.append(line.rstrip())
            if marker in line and not found:
                found.append((time.monotonic() - t0, line.strip()))
    th = threading.Thread(target=read, daemon=True)
    th.start()
    try:
        ctl.wait(timeout=60)
    except subprocess.TimeoutExpired:
        ctl.kill()
    th.join(5)
    rig.terminate()
    rig.wait(30)
    text = "\n".join(lines)
    return {"case": name, "seconds": round(found[0][0], 2) if found else None, "exit": ctl.returncode,
            "traceback": "Traceback" in text, "message": found[0][1][:300] if found else text[-300:]}


def main(argv: list[str]) -> int:
    names = argv or list(CASES)
    with tempfile.TemporaryDirectory() as tmp:
        os.environ["HIL_LOCALBUS_DIR"] = str(Path(tmp) / "bus")
        rows = [one(n, Path(tmp)) for n in names]
    for r in rows:
        print(json.dumps(r))
    print("\n| misconfiguration | message after [s] | exit | traceback | message |\n|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['case']} | {r['seconds']} | {r['exit']} | {'yes' if r['traceback'] else 'no'} | {r['message']} |")
    return 0 if all(r["seconds"] is not None and r["seconds"] <= 3.0 and not r["traceback"] for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
