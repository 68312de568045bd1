"""`hil bench`: the loop's timing against the machine's own floor, measured side by side in one run.

- jitter: the controller against the real-time rig, vs the same sleep-then-spin loop doing no work
  (stdlib only, same real-time set-up), vs `cyclictest` (Debian rt-tests) where installed;
- latency: DRIVE_CMD -> echoing ENCODER (lockstep: the rig answers at once) vs a bare python-can
  ping-pong between two processes on the same bus;
- controller step cost per case; lockstep speed (x real time for the 15 s experiment).
Everything runs in subprocesses on the given bus; results are printed and written as JSON.
"""
from __future__ import annotations

import json
import math
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from controller.base import Measurement
from controller.cases import CASES, make_controller
from controller.trajectory import Trajectory
from drivers.device import measurement_model
from hil.config import ExperimentConfig, RealtimeConfig
from virtual_rig.plant import CranePlant
from virtual_rig.sensors import PsdCamera


def _q(a, qs=(50, 99, 99.9, 100)) -> dict:
    a = np.asarray(a, dtype=float)
    return {("max" if q == 100 else "median" if q == 50 else f"p{q:g}"): round(float(np.percentile(a, q)), 2)
            for q in qs}


# --- in-process measurements ---------------------------------------------------

def step_cost(exp: ExperimentConfig) -> dict:
    """Controller step cost [us] per case, on the measurements of a closed-loop run."""
    out = {}
    for case in sorted(CASES):
        plant, camera = CranePlant(exp.rig, exp.disturbances), PsdCamera(exp.psd)
        camera.prime(plant.state.theta)
        traj, ctrl = Trajectory(exp.trajectory, exp.controller.nominal), make_controller(case, exp.controller)
        dt, st, cost = exp.dt, plant.state, []
        crank = measurement_model(exp)["crank_angle"]
        for k in range(exp.n_steps + 1):
            camera.update(k * dt, st.theta)
            m = Measurement(crank(st.q), camera.latest.angle_urad * 1e-6)
            ref = traj.sample(k * dt)
            t0 = time.perf_counter_ns()
            o = ctrl.step(m, ref, dt)
            cost.append((time.perf_counter_ns() - t0) / 1000)
            plant.step(o.current_cmd, dt)
        out[case] = _q(cost, (50, 99))
    return out


def baseline_loop(rate_hz: float, seconds: float, rt: RealtimeConfig) -> dict:
    """The same wait as the controller (sleep then spin, absolute deadlines), doing nothing else."""
    from runtime.realtime import apply_realtime, restore_realtime, wait_until
    setup = apply_realtime(rt)
    period, spin = 1.0 / rate_hz, rt.spin_us * 1e-6
    n = int(seconds * rate_hz)
    jit = np.empty(n)
    clock = time.monotonic
    base = clock() + period
    overruns = 0
    for k in range(n):
        d = base + k * period
        now = wait_until(d, spin, clock)
        jit[k] = (now - d) * 1e6
        if clock() > d + period:
            overruns += 1
    restore_realtime(setup)
    return {"wake_jitter_us": _q(jit), "overruns": overruns, "cycles": n, "realtime": setup.report}


def echo_server(bus_kw: dict, seconds: float) -> None:
    """Ping-pong peer: answers every frame with id 0x7E0 by one with id 0x7E1, same data."""
    import can
    bus = can.Bus(**bus_kw)
    end = time.monotonic() + seconds
    print("ready", flush=True)
    while time.monotonic() < end:
        m = bus.recv(0.1)
        if m is not None and m.arbitration_id == 0x7E0:
            bus.send(can.Message(arbitration_id=0x7E1, data=m.data, is_extended_id=False))
    bus.shutdown()


def ping_pong(bus_kw: dict, n: int = 5000) -> dict:
    import can
    peer = subprocess.Popen([sys.executable, "-c", f"from hil.offline.bench import echo_server; echo_server({bus_kw!r}, 120)"],
                            stdout=subprocess.PIPE, text=True)
    try:
        assert peer.stdout.readline().strip() == "ready"
        bus = can.Bus(**bus_kw)
        time.sleep(0.3)
        rtt = []
        for i in range(n + 100):
            data = i.to_bytes(8, "little")
            t0 = time.perf_counter()
            bus.send(can.Message(arbitration_id=0x7E0, data=data, is_extended_id=False))
            while True:
                m = bus.recv(1.0)
                if m is None:
                    raise RuntimeError("ping-pong peer does not answer")
                if m.arbitration_id == 0x7E1 and bytes(m.data) == data:
                    break
            if i >= 100:                      # warm-up excluded
                rtt.append((time.perf_counter() - t0) * 1e6)
        bus.shutdown()
        return {"rtt_us": _q(rtt), "round_trips": n}
    finally:
        peer.kill()
        peer.wait()


# --- runs over the bus -------------------------------------------------------

def _pair(bus_argv: list[str], cfg_text: str, lockstep: bool, workdir: Path, tag: str, timeout: float) -> dict:
    cfg = workdir / f"{tag}.toml"
    cfg.write_text(cfg_text)
    mode = ["--lockstep"] if lockstep else []
    hil = [sys.executable, "-m", "hil.cli"]
    # a long drive watchdog: a host stall of > 20 ms (this shared machine has them) must not end the
    # measurement early; the jitter figures then show the stall instead
    rig = subprocess.Popen([*hil, "rig", *bus_argv, *mode, "--config", str(cfg), "--watchdog-ms", "500"],
                           stdout=subprocess.DEVNULL,
                           stderr=subprocess.DEVNULL)
    try:
        run_dir = workdir / tag
        subprocess.run([*hil, "control", *bus_argv, *mode, "--config", str(cfg), "--case", "5", "--run-dir",
                        str(run_dir), "--no-progress"], stdout=subprocess.DEVNULL, timeout=timeout)
        return json.loads((run_dir / "result.json").read_text())
    finally:
        rig.terminate()
        rig.wait()


def cyclictest(rate_hz: float, seconds: float, priority: int) -> dict | None:
    exe = shutil.which("cyclictest")
    if exe is None:
        return None
    interval = int(round(1e6 / rate_hz))
    p = subprocess.run([exe, "-m", "-q", "-t1", f"-p{priority}", f"-i{interval}", f"-D{int(seconds)}", "-h20000"],
                       capture_output=True, text=True)
    hist = {}
    for line in p.stdout.splitlines():
        parts = line.split()
        if len(parts) == 2 and parts[0].isdigit() and parts[1].isdigit():
            hist[int(parts[0])] = int(parts[1])
    if not hist:
        return {"error": (p.stderr or p.stdout)[-300:]}
    lat = np.repeat(np.array(list(hist), dtype=float), list(hist.values()))
    return {"wake_jitter_us": _q(lat), "cycles": int(lat.size)}


def stages(seconds: float, rates: list[float]) -> list[tuple[str, float]]:
    """The bench's stages in order, with the time each is expected to take [s] (for the progress bar)."""
    s = [("controller step cost per case", 5.0), ("lockstep 15 s experiment over the bus, 3 runs", 30.0),
         ("ping-pong baseline", 5.0)]
    for rate in rates:
        s += [(f"{rate:g} Hz: stdlib baseline loop", seconds), (f"{rate:g} Hz: cyclictest", seconds),
              (f"{rate:g} Hz: controller vs the real-time rig, telemetry on", seconds + 8),
              (f"{rate:g} Hz: controller vs the real-time rig, telemetry off", seconds + 8)]
    return s


def run_bench(bus_argv: list[str], bus_kw: dict, seconds: float, rates: list[float], out=print) -> dict:
    """`out(stage)` is called as each stage of `stages(seconds, rates)` starts."""
    exp = ExperimentConfig()
    from hil.provenance import git_revision, iso
    res: dict = {"machine": {"cpus": len(__import__("os").sched_getaffinity(0)), "python": sys.version.split()[0]},
                 "measured_at": {"commit": git_revision(), "date": iso(time.time())}}
    names = iter(name for name, _ in stages(seconds, rates))
    out(next(names))
    res["step_cost_us"] = step_cost(exp)
    work = Path(tempfile.mkdtemp(prefix="hil-bench-"))
    out(next(names))
    lk = [_pair(bus_argv, "", True, work, f"lockstep{i}", 900) for i in range(3)]
    walls = [r["timing"]["wall_s"] for r in lk]
    res["lockstep"] = {"x_real_time_median": round(15.0 / statistics.median(walls), 2), "wall_s": walls,
                       "echo_latency_us": lk[0]["timing"]["latency_us"]}
    out(next(names))
    res["ping_pong"] = ping_pong(bus_kw)
    res["latency_overhead_ratio"] = round(res["lockstep"]["echo_latency_us"]["median"]
                                          / res["ping_pong"]["rtt_us"]["median"], 2)
    res["jitter"] = {}
    for rate in rates:
        out(next(names))
        base = baseline_loop(rate, seconds, exp.realtime)
        out(next(names))
        ct = cyclictest(rate, seconds, exp.realtime.sched_priority or 80)
        cfg = (f"control_rate_hz = {rate}\n[trajectory]\nduration = {max(seconds, 6.0)}\n"
               f"[encoder]\nrate_hz = {rate}\n[psd]\nrate_hz = {rate}\n[safety]\nsensor_timeout_periods = {20 * rate / 1000}\n")
        # telemetry on, with a live subscriber reading everything (hil watch --raw), then off
        watcher = subprocess.Popen([sys.executable, "-m", "hil.cli", "watch", "--raw", "--duration",
                                    str(seconds + 60)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        out(next(names))
        try:
            r = _pair(bus_argv, cfg, False, work, f"rt{int(rate)}", seconds + 120)
        finally:
            watcher.terminate()
            watcher.wait()
        out(next(names))
        r_off = _pair(bus_argv, cfg + "[telemetry]\nenabled = false\n", False, work, f"rt{int(rate)}off",
                      seconds + 120)
        t, t_off = r["timing"], r_off["timing"]
        entry = {"controller": {"wake_jitter_us": t["wake_jitter_us"], "overruns": t["overruns"], "cycles": t["cycles"],
                                "overruns_per_1000": round(1000 * t["overruns"] / max(t["cycles"], 1), 2),
                                "compute_us": t["compute_us"], "phases_us": t.get("phases_us"),
                                "echo_latency_us": t["latency_us"], "result": r["result"],
                                "telemetry": r.get("telemetry")},
                 "controller_telemetry_off": {"wake_jitter_us": t_off["wake_jitter_us"], "overruns": t_off["overruns"],
                                              "cycles": t_off["cycles"],
                                              "compute_us": t_off["compute_us"], "result": r_off["result"]},
                 "stdlib_loop": base, "cyclictest": ct}
        b = base["wake_jitter_us"]["p99"]
        entry["p99_ratio_vs_stdlib_loop"] = round(t["wake_jitter_us"]["p99"] / b, 2) if b else None
        if ct and "wake_jitter_us" in ct and ct["wake_jitter_us"]["p99"]:
            entry["p99_ratio_vs_cyclictest"] = round(t["wake_jitter_us"]["p99"] / ct["wake_jitter_us"]["p99"], 2)
        off = t_off["wake_jitter_us"]["p99"]
        entry["p99_ratio_telemetry_on_vs_off"] = round(t["wake_jitter_us"]["p99"] / off, 2) if off else None
        res["jitter"][str(int(rate))] = entry
    shutil.rmtree(work, ignore_errors=True)
    return res


def summary_table(res: dict) -> str:
    """The figures that matter, as ratios against the same run's baselines, in a few lines."""
    def q(d, k="p99"):
        return "-" if not d or d.get(k) is None else f"{d[k]:.1f}"
    lines = [f"machine: {res['machine']['cpus']} CPUs, Python {res['machine']['python']}",
             "controller step cost [us, median]: " + "  ".join(f"case {c} {v['median']:.1f}" if isinstance(v, dict)
                                                              else f"case {c} {v}" for c, v in res["step_cost_us"].items()),
             f"lockstep: {res['lockstep']['x_real_time_median']}x real time; echo latency median "
             f"{q(res['lockstep']['echo_latency_us'], 'median')} us = {res['latency_overhead_ratio']}x a python-can ping-pong",
             "",
             f"{'rate':>6} {'p99 jitter [us]':>16} {'vs stdlib loop':>15} {'vs cyclictest':>14} {'telemetry on/off':>17} "
             f"{'overruns/1000':>14}  result"]
    for rate, e in res["jitter"].items():
        c = e["controller"]
        lines.append(f"{rate:>5}Hz {q(c['wake_jitter_us']):>16} {str(e.get('p99_ratio_vs_stdlib_loop')):>15} "
                     f"{str(e.get('p99_ratio_vs_cyclictest', '-')):>14} {str(e.get('p99_ratio_telemetry_on_vs_off')):>17} "
                     f"{c['overruns_per_1000']:>14}  {c['result']}")
    for rate, e in res["jitter"].items():
        ph = e["controller"].get("phases_us")
        if ph:
            lines.append(f"{rate:>5}Hz cycle phases [us, median / p99]: " + ", ".join(
                f"{p.removesuffix('_us')} {q(v, 'median')} / {q(v)}" for p, v in ph.items()))
    return "\n".join(lines)


# --- hil bench --compare ------------------------------------------------------------------------

# The figures a comparison checks: (pattern of the dotted path in the JSON, what is worse, floor).
# A figure's "worse factor" is new / old where higher is worse and old / new where lower is;
# `floor` is added to both sides (0.5 overruns per 1000 is noise, not a factor of infinity over 0).
# Same-run ratios (against the stdlib loop, cyclictest, a ping-pong) come first: on a noisy host
# they move less than the absolute figures beside them.
COMPARED = (
    ("jitter.*.p99_ratio_vs_stdlib_loop", "higher", 0.0),
    ("jitter.*.p99_ratio_vs_cyclictest", "higher", 0.0),
    ("latency_overhead_ratio", "higher", 0.0),
    ("lockstep.x_real_time_median", "lower", 0.0),
    ("step_cost_us.*.median", "higher", 0.0),
    ("jitter.*.controller.overruns_per_1000", "higher", 1.0),
    ("jitter.*.controller.compute_us.median", "higher", 0.0),
    ("jitter.*.controller.phases_us.*.median", "higher", 2.0),     # a phase of a few us: +2 us is noise
    ("jitter.*.controller.wake_jitter_us.p99", "higher", 0.0),
    ("jitter.*.controller.echo_latency_us.median", "higher", 0.0),
)


def _flat(d, prefix="") -> dict:
    out = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(_flat(v, key + "."))
        elif isinstance(v, (int, float)) and not isinstance(v, bool) or v is None:
            out[key] = v
    return out


@dataclass(frozen=True)
class Compared:
    figure: str           # dotted path in the bench JSON
    old: float | None
    new: float | None
    worse: float          # factor by which the new figure is worse (< 1: better); nan if not measured
    regressed: bool


def compare(old: dict, new: dict, threshold: float) -> list[Compared]:
    """Each COMPARED figure of the baseline `old` against `new`: regressed when worse by more than
    `threshold` (a factor), or measured in the baseline and missing now."""
    from fnmatch import fnmatchcase
    fo, fn = _flat(old), _flat(new)
    rows = []
    for pattern, worse_is, floor in COMPARED:
        for key in sorted(k for k in fo if fnmatchcase(k, pattern)):
            a, b = fo[key], fn.get(key)
            if a is None:
                continue                                  # not measured in the baseline either
            if b is None:
                rows.append(Compared(key, a, None, math.nan, True))
                continue
            hi, lo = (b, a) if worse_is == "higher" else (a, b)
            w = (hi + floor) / (lo + floor) if lo + floor > 0 else (1.0 if hi + floor == 0 else math.inf)
            rows.append(Compared(key, a, b, w, w > threshold))
    return rows


def compare_table(rows: list[Compared], threshold: float, baseline: dict) -> str:
    src = baseline.get("measured_at", {})
    lines = [f"against the baseline of commit {src.get('commit', '?')} ({src.get('date', '?')}), "
             f"regression = worse by more than {threshold:g}x:",
             f"{'figure':<48} {'baseline':>10} {'now':>10} {'worse by':>9}"]
    for r in rows:
        now = "missing" if r.new is None else f"{r.new:.4g}"
        lines.append(f"{r.figure:<48} {r.old:>10.4g} {now:>10} {r.worse:>8.2f}x" + ("  REGRESSION" if r.regressed else ""))
    bad = sum(r.regressed for r in rows)
    lines.append(f"{bad} of {len(rows)} figures regressed" if bad else f"no regression in {len(rows)} figures")
    return "\n".join(lines)
