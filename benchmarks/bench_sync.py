"""Real-time case 5 with and without SYNC, over many runs: the spread of arrival sway and chattering.

Against a rig whose true parameters differ from the nominal model (torque constant -15 %, load
+25 %, trolley +0.3 kg), where a sample one period old costs the most (issue 13). Each run starts
a fresh `hil rig` and `hil control` pair on a crane_local channel of its own, without telemetry.

    ../shared/tools/netns-run .venv/bin/python benchmarks/bench_sync.py [RUNS] [VARIANT...]

VARIANT: v1 (protocol v1, rig on its own clock), v1-sync (protocol v1 sampled on SYNC), lab (CiA 402 +
DBC, always on SYNC). Prints one JSON line per run and a summary table (median, min, max).
"""
from __future__ import annotations

import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
OTHER_RIG = """
[rig]
torque_constant = 0.035
load_mass = 1.25
trolley_mass = 3.8

[safety]
sensor_timeout_periods = 100.0
"""
VARIANTS = {
    "v1": "",
    "v1-sync": "[device.sync]\nenabled = true\n",
    "lab": (ROOT / "examples" / "lab.toml").read_text().replace('"lab_psd.dbc"', f'"{ROOT / "examples" / "lab_psd.dbc"}"')
    .replace("heartbeat_timeout_ms = 250.0", "heartbeat_timeout_ms = 1000.0"),
}


def one_run(variant: str, k: int, work: Path) -> dict:
    cfg = work / f"{variant}.toml"
    cfg.write_text(VARIANTS[variant] + OTHER_RIG)
    bus = ["-i", "crane_local", "-c", f"sync{os.getpid()}-{variant}-{k}"]
    py = [sys.executable, "-m", "hil.cli"]
    rig = subprocess.Popen([*py, "rig", *bus, "--config", str(cfg), "--no-telemetry", "--watchdog-ms", "300"],
                           stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    run_dir = work / f"{variant}-{k}"
    try:
        subprocess.run([*py, "control", *bus, "--config", str(cfg), "--no-telemetry", "--case", "5", "--run-dir",
                        str(run_dir), "--no-progress"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                       timeout=300)
    finally:
        rig.terminate()
        rig.wait(30)
    res = json.loads((run_dir / "result.json").read_text())
    out = {"variant": variant, "run": k, "complete": res["complete"], "result": res["result"][:80],
           "latency_median_us": res["timing"]["latency_us"]["median"], "overruns": res["timing"]["overruns"]}
    if res["complete"]:
        m = res["metrics"]
        out.update(sway_pp_deg=round(m["sway_peak_to_peak"], 4), chattering_A_s=round(m["current_total_variation"], 1),
                   overshoot_m=round(m["max_overshoot"], 5), sse_m=round(m["steady_state_error"], 6))
    return out


def main(runs: int = 20, variants=("v1", "v1-sync")) -> dict:
    got: dict[str, list[dict]] = {v: [] for v in variants}
    with tempfile.TemporaryDirectory() as d:
        for k in range(runs):
            for v in variants:                      # interleaved: the machine's load hits every variant alike
                r = one_run(v, k, Path(d))
                got[v].append(r)
                print(json.dumps(r), flush=True)
    summary = {}
    for v, rs in got.items():
        ok = [r for r in rs if r["complete"]]
        row = {"runs": len(rs), "completed": len(ok)}
        for key in ("sway_pp_deg", "chattering_A_s", "latency_median_us"):
            xs = [r[key] for r in ok if r.get(key) is not None]
            if xs:
                row[key] = {"median": round(statistics.median(xs), 4), "min": min(xs), "max": max(xs)}
        row["runs_sway_pp_over_0.05_deg"] = sum(1 for r in ok if r["sway_pp_deg"] > 0.05)
        summary[v] = row
    print(json.dumps(summary, indent=1))
    return summary


if __name__ == "__main__":
    t0 = time.monotonic()
    n = int(sys.argv[1]) if len(sys.argv) > 1 else 20
    main(n, tuple(sys.argv[2:]) or ("v1", "v1-sync"))
    print(f"wall {time.monotonic() - t0:.0f} s")
