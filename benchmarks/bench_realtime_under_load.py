"""Real-time case 5 (`hil rig` + `hil control`, crane_local) on a busy host: false stops and how far
each completed run is from offline (issue 18, items 4 and 10).

BUSY processes spin beside the pair at the normal scheduler (a shared lab PC, a CI machine); the
controller and the rig run as always (SCHED_FIFO 80 and 70 where permitted). `--config`: the run's
TOML (default: the built-in `paper` configuration with its default safety limits, so a stop is a
false stop on a healthy rig). Prints one JSON line per run (result, stall, held cycles, overshoot
and arrival sway against offline), then the summary.

    ../shared/tools/netns-run .venv/bin/python benchmarks/bench_realtime_under_load.py \
        [--runs 10] [--busy 4] [--config FILE] [--case 5]
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SPIN = "import time\nwhile True:\n    sum(i * i for i in range(10000))\n"


def one(tmp: Path, k: int, config: str | None, case: int) -> dict:
    env = dict(os.environ, HIL_LOCALBUS_DIR=str(tmp / f"bus{k}"))
    bus = ["-i", "crane_local", "-c", f"bench{k}"]
    cfg = ["--config", config] if config else []
    run_dir = tmp / f"run{k}"
    hil = [sys.executable, "-m", "hil.cli"]
    rig = subprocess.Popen([*hil, "rig", *bus, *cfg], env=env, cwd=ROOT, stdout=subprocess.PIPE,
                           stderr=subprocess.STDOUT, text=True)
    try:
        load0 = os.getloadavg()[0]
        p = subprocess.run([*hil, "control", *bus, *cfg, "--case", str(case), "--run-dir", str(run_dir)],
                           env=env, cwd=ROOT, capture_output=True, text=True, timeout=300)
    finally:
        rig.terminate()
        try:
            rig_out = rig.communicate(timeout=30)[0]
        except subprocess.TimeoutExpired:
            rig.kill()
            rig_out = rig.communicate()[0]
    line = next((x for x in rig_out.splitlines() if x.startswith("rig summary ")), None)
    rs = json.loads(line[len("rig summary "):]) if line else {}
    res_file = run_dir / "result.json"
    r = json.loads(res_file.read_text()) if res_file.exists() else {}
    t = r.get("timing", {})
    m = r.get("metrics") or {}
    return {"run": k, "exit": p.returncode, "complete": bool(r.get("complete")),
            "result": str(r.get("result", p.stdout[-200:] + p.stderr[-200:]))[:160],
            "load": round(max(load0, os.getloadavg()[0]), 2), "overruns": t.get("overruns"),
            "wake_p99_ms": round((t.get("wake_jitter_us", {}).get("p99") or 0) / 1e3, 2),
            "stall_ms": round((t.get("wake_jitter_us", {}).get("max") or 0) / 1e3, 1),
            "held_cycles": r.get("held_cycles"), "cycles": r.get("cycles"),
            "compute_max_ms": round((t.get("compute_us", {}).get("max") or 0) / 1e3, 1),
            "rig_overruns": rs.get("overruns"), "rig_watchdog_gap_ms": rs.get("watchdog_gap_ms"),
            "rig_max_late_ms": rs.get("max_late_ms"), "rig_max_late_at_s": rs.get("max_late_at_s"),
            "stop_cycle": None if r.get("complete") else r.get("cycles"),
            "demoted": [x for x in (r.get("realtime") or []) + (rs.get("realtime") or []) if "normal" in str(x)][:2],
            "overshoot_mm": round(m["max_overshoot"] * 1e3, 2) if m else None,
            "sway_pp_deg": round(m["sway_peak_to_peak"], 4) if m else None}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=10)
    ap.add_argument("--busy", type=int, default=4)
    ap.add_argument("--config", default=None)
    ap.add_argument("--case", type=int, default=5)
    a = ap.parse_args(argv)
    a.config = str(Path(a.config).resolve()) if a.config else None
    sys.path.insert(0, str(ROOT))
    from hil.config import load_config
    from hil.offline.simulate import run_offline
    off = run_offline(load_config(a.config), a.case).metrics
    print(json.dumps({"offline_overshoot_mm": round(off.max_overshoot * 1e3, 2),
                      "offline_sway_pp_deg": round(off.sway_peak_to_peak, 4)}), flush=True)
    hogs = [subprocess.Popen([sys.executable, "-c", SPIN]) for _ in range(a.busy)]
    rows = []
    try:
        time.sleep(5)                                           # let the load average see them
        with tempfile.TemporaryDirectory() as tmp:
            for k in range(a.runs):
                rows.append(one(Path(tmp), k, a.config, a.case))
                print(json.dumps(rows[-1]), flush=True)
    finally:
        for h in hogs:
            h.kill()
            h.wait()
    done = [r for r in rows if r["complete"]]
    loads = sorted(r["load"] for r in rows)
    print(f"\n{len(done)} of {len(rows)} completed with {a.busy} busy processes beside; load average "
          f"{loads[0]}-{loads[-1]} (median {statistics.median(loads)})")
    if done:
        dev = sorted(abs(r["overshoot_mm"] - off.max_overshoot * 1e3) for r in done)
        sway = sorted(r["sway_pp_deg"] for r in done)
        stall = sorted(r["stall_ms"] for r in done)
        print(f"overshoot off offline: median {statistics.median(dev):.2f} mm, max {dev[-1]:.2f} mm; arrival sway "
              f"p-p median {statistics.median(sway):.4f} deg, max {sway[-1]:.4f} (offline {off.sway_peak_to_peak:.4f}); "
              f"longest stall median {statistics.median(stall):.1f} ms, max {stall[-1]:.1f} ms")
    for r in rows:
        if not r["complete"]:
            print(f"  run {r['run']}: {r['result']}")
    return 0 if len(done) == len(rows) else 1


if __name__ == "__main__":
    sys.exit(main())
