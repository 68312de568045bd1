"""`hil demo --config examples/lab.toml` on a busy host: how many of N runs complete (issue 17, item 5).

BUSY processes spin beside the demo at the normal scheduler (what a shared lab PC or a CI machine
runs next to it); the demo's controller and rig run as they always do (SCHED_FIFO 80 and 70 where
permitted). Each run gets a crane_local folder of its own. Prints one JSON line per run, then the
count, the load average seen and the reasons of runs that did not complete.

    ../shared/tools/netns-run .venv/bin/python benchmarks/bench_loaded_demo.py [RUNS] [BUSY]
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SPIN = "import time\nwhile True:\n    sum(i * i for i in range(10000))\n"


def main(runs: int = 10, busy: int = 2) -> int:
    hogs = [subprocess.Popen([sys.executable, "-c", SPIN]) for _ in range(busy)]
    rows = []
    try:
        time.sleep(5)                                           # let the load average see them
        with tempfile.TemporaryDirectory() as tmp:
            for k in range(runs):
                env = dict(os.environ, HIL_LOCALBUS_DIR=str(Path(tmp) / f"bus{k}"))
                out = Path(tmp) / f"runs{k}"
                load0 = os.getloadavg()[0]
                t0 = time.monotonic()
                p = subprocess.run([sys.executable, "-m", "hil.cli", "demo", "--config", str(ROOT / "examples" / "lab.toml"),
                                    "--out", str(out)], capture_output=True, text=True, env=env, cwd=ROOT, timeout=600)
                res = next(iter(out.glob("**/result.json")), None)
                r = json.loads(res.read_text()) if res else {}
                row = {"run": k, "exit": p.returncode, "complete": bool(r.get("complete")),
                       "result": str(r.get("result", p.stdout[-200:]))[:160], "load": round(max(load0, os.getloadavg()[0]), 2),
                       "overruns": r.get("timing", {}).get("overruns"), "wall_s": round(time.monotonic() - t0, 1),
                       "wake_p99_us": r.get("timing", {}).get("wake_jitter_us", {}).get("p99")}
                rows.append(row)
                print(json.dumps(row), flush=True)
    finally:
        for h in hogs:
            h.kill()
            h.wait()
    done = sum(r["complete"] for r in rows)
    loads = sorted(r["load"] for r in rows)
    print(f"\n{done} of {len(rows)} completed with {busy} busy processes beside; load average "
          f"{loads[0]}-{loads[-1]} (median {loads[len(loads) // 2]})")
    for r in rows:
        if not r["complete"]:
            print(f"  run {r['run']}: {r['result']}")
    return 0 if done == len(rows) else 1


if __name__ == "__main__":
    a = [int(x) for x in sys.argv[1:]]
    sys.exit(main(*a))
