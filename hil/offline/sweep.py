"""Robustness sweeps: one case over N randomly perturbed rigs, the distribution of every Table II figure.

Each scenario i perturbs the configured one (`[sweep]`): true masses, rope length, friction incl.
stiction, torque constant, drag torque, wind gust, encoder resolution, camera latency and noise,
drawn from numpy's generator seeded with (seed, i), so scenario i is the same whatever N is and can
be replayed alone: its configuration is written as TOML (`hil simulate --config worst_1.toml`). The
runs go through hil/offline/batch.py (all scenarios at once, equal to `run_offline` of each to 1e-9),
the figures through hil/offline/metrics.py (the same definitions as Table II).
"""
from __future__ import annotations

import csv
import math
from dataclasses import dataclass, fields, replace
from pathlib import Path
from typing import Callable

import numpy as np

from controller.errors import require
from hil.offline.batch import run_batch
from hil.offline.metrics import Metrics, compute_metrics


@dataclass(frozen=True)
class SweepConfig:
    """`[sweep]`: how the scenarios are drawn (uniform distributions) and what counts as a failure."""
    n: int = 1000                       # scenarios
    seed: int = 1
    batch: int = 500                    # scenarios simulated together (memory: ~3 x 8 bytes x steps x batch)
    trolley_mass_rel: float = 0.2       # true value x U(1 - rel, 1 + rel), around the scenario's
    load_mass_rel: float = 0.3
    rope_length_rel: float = 0.1
    friction_rel: float = 0.2           # Coulomb and static friction scaled together
    torque_constant_rel: float = 0.1
    drag_torque_rel: float = 0.1
    gust_max: float = 0.3               # a gust of U(0, max) N on the load, 1 s long, starting U(t0, duration - 1) s
    psd_latency_max_s: float = 0.005    # camera latency U(0, max) [s] (in whole control periods)
    psd_noise_max: float = 5e-5        # camera noise std U(0, max) [rad]
    encoder_counts_min: int = 4096      # counts per motor revolution: a power of 2 from this to the configured
    stale_max: float = 0.0              # loop effects (hil/offline/effects.py): P(stale sample) U(0, max) per run
    late_max: float = 0.0               # P(late cycle) U(0, max) per run
    limit_overshoot_m: float = 0.05     # pass limits: |max overshoot|, |SSE|, arrival sway p-p
    limit_sse_m: float = 0.005
    limit_sway_deg: float = 0.2

    def __post_init__(self) -> None:
        require(isinstance(self.n, int) and self.n >= 1, "sweep.n", self.n, "must be an integer >= 1")
        require(isinstance(self.batch, int) and self.batch >= 1, "sweep.batch", self.batch, "must be an integer >= 1")
        require(isinstance(self.encoder_counts_min, int) and self.encoder_counts_min >= 64, "sweep.encoder_counts_min",
                self.encoder_counts_min, "must be an integer >= 64")
        for f in fields(self):
            v = getattr(self, f.name)
            if f.name.endswith(("_rel", "_max", "_max_s")) or f.name.startswith("limit_"):
                if f.name in ("stale_max", "late_max"):
                    require(isinstance(v, (int, float)) and 0 <= v <= 1, f"sweep.{f.name}", v, "must be in [0, 1]")
                require(isinstance(v, (int, float)) and math.isfinite(v) and v >= 0, f"sweep.{f.name}", v,
                        "must be a finite number >= 0")
        for f in fields(self):
            if f.name.endswith("_rel"):
                require(getattr(self, f.name) < 1.0, f"sweep.{f.name}", getattr(self, f.name), "must be < 1")


PARAMETERS = ("trolley_mass", "load_mass", "rope_length", "friction_scale", "torque_constant", "drag_torque",
              "gust_force", "gust_start", "encoder_counts", "psd_latency_s", "psd_noise_std", "stale_probability",
              "late_probability")


def scenario(exp, i: int):
    """(the configuration of scenario i, its drawn parameters)."""
    sw = exp.sweep
    rng = np.random.default_rng([sw.seed, i])

    def rel(r):
        return float(rng.uniform(1.0 - r, 1.0 + r))
    rig, d, tr = exp.rig, exp.disturbances, exp.trajectory
    p = {"trolley_mass": rig.trolley_mass * rel(sw.trolley_mass_rel), "load_mass": rig.load_mass * rel(sw.load_mass_rel),
         "rope_length": rig.rope_length * rel(sw.rope_length_rel), "friction_scale": rel(sw.friction_rel),
         "torque_constant": rig.torque_constant * rel(sw.torque_constant_rel),
         "drag_torque": d.actuator_torque * rel(sw.drag_torque_rel)}
    p["gust_force"] = float(rng.uniform(0.0, sw.gust_max))
    p["gust_start"] = float(rng.uniform(tr.t0, max(tr.t0, tr.duration - 1.0)))
    top = exp.encoder.counts_per_rev
    choices = [c for c in (sw.encoder_counts_min << k for k in range(16)) if c <= top] or [top]
    p["encoder_counts"] = int(choices[int(rng.integers(len(choices)))])
    p["psd_latency_s"] = round(float(rng.uniform(0.0, sw.psd_latency_max_s)) * exp.control_rate_hz) / exp.control_rate_hz
    p["psd_noise_std"] = float(rng.uniform(0.0, sw.psd_noise_max))
    p["stale_probability"] = float(rng.uniform(0.0, sw.stale_max))
    p["late_probability"] = float(rng.uniform(0.0, sw.late_max))
    effects = exp.loop_effects
    if sw.stale_max > 0 or sw.late_max > 0:
        effects = replace(effects, stale_probability=p["stale_probability"], late_probability=p["late_probability"],
                          seed=2000 + i)
    cfg = replace(exp,
                  rig=replace(rig, trolley_mass=p["trolley_mass"], load_mass=p["load_mass"], rope_length=p["rope_length"],
                              coulomb_friction=rig.coulomb_friction * p["friction_scale"],
                              static_friction=rig.static_friction * p["friction_scale"],
                              torque_constant=p["torque_constant"]),
                  disturbances=replace(d, actuator_torque=p["drag_torque"],
                                       **({"wind": "gust", "wind_force": p["gust_force"], "wind_start": p["gust_start"],
                                           "wind_duration": 1.0} if d.wind == "none" and p["gust_force"] > 0 else {})),
                  encoder=replace(exp.encoder, counts_per_rev=p["encoder_counts"]),
                  psd=replace(exp.psd, latency_s=p["psd_latency_s"], noise_std=p["psd_noise_std"], seed=1000 + i),
                  loop_effects=effects)
    return cfg, p


@dataclass
class SweepResult:
    case: int
    params: list[dict]
    metrics: list[Metrics]
    failed: np.ndarray          # bool per scenario: outside a pass limit
    wall_s: float


METRICS = ("max_overshoot", "steady_state_error", "sway_peak_to_peak", "current_total_variation", "current_hf_rms",
           "saturation_share")


# One factor taken out of every drawn scenario at a time (`hil sweep --counterfactuals`): the same
# draws otherwise, so the change in the failure rate is that factor's share.
COUNTERFACTUALS: dict[str, Callable] = {
    "no gust": lambda c: replace(c, disturbances=replace(c.disturbances, wind="none")),
    "no drag torque": lambda c: replace(c, disturbances=replace(c.disturbances, actuator_torque=0.0)),
    "no Stribeck peak (F_s = F_c)": lambda c: replace(c, rig=replace(c.rig, static_friction=c.rig.coulomb_friction)),
    "no rail friction": lambda c: replace(c, rig=replace(c.rig, coulomb_friction=0.0, static_friction=0.0)),
    "ideal camera (no latency, no noise)": lambda c: replace(c, psd=replace(c.psd, latency_s=0.0, noise_std=0.0)),
}


def run_sweep(exp, case: int, progress=lambda done, total: None, remove: str | None = None) -> SweepResult:
    """The case over the drawn scenarios; `remove`: a COUNTERFACTUALS key, that factor taken out of each."""
    import time
    change = COUNTERFACTUALS[remove] if remove is not None else (lambda c: c)
    sw = exp.sweep
    t_start = time.perf_counter()
    params, metrics = [], []
    total = sw.n * (exp.n_steps + 1)
    done = 0
    tr = exp.trajectory
    for start in range(0, sw.n, sw.batch):
        idx = range(start, min(sw.n, start + sw.batch))
        cfgs = []
        for i in idx:
            c, p = scenario(exp, i)
            cfgs.append(change(c))
            params.append({"scenario": i, **p})
        b = run_batch(cfgs, case, progress=lambda k, n, base=done, m=len(cfgs): progress(base + k * m, total))
        for j in range(len(cfgs)):
            metrics.append(compute_metrics(b.time, b.position_error[:, j], b.sway_angle[:, j], b.current_cmd[:, j],
                                           tr.t0, tr.t_travel, exp.controller.current_limit, exp.metrics))
        done += len(cfgs) * (exp.n_steps + 1)
        progress(done, total)
    return SweepResult(case, params, metrics, failed_of(metrics, sw), time.perf_counter() - t_start)


def failed_of(metrics: list[Metrics], sw: SweepConfig) -> np.ndarray:
    """Per run: outside a pass limit (|overshoot|, |SSE| either sign, sway p-p; a nan figure fails)."""
    return np.array([not (abs(m.max_overshoot) <= sw.limit_overshoot_m and abs(m.steady_state_error) <= sw.limit_sse_m
                          and m.sway_peak_to_peak <= sw.limit_sway_deg) for m in metrics])


def distribution_table(r: SweepResult, exp) -> str:
    sw = exp.sweep
    n = len(r.metrics)
    lines = [f"case {r.case}: {n} scenarios x {exp.trajectory.duration:g} s in {r.wall_s:.1f} s "
             f"({n * exp.trajectory.duration / r.wall_s:.0f}x real time aggregate)",
             f"{'metric':<26} {'median':>12} {'p95':>12} {'worst':>12}",
             "-" * 65]
    for k in METRICS:
        v = np.array([getattr(m, k) for m in r.metrics], float)
        mag = np.abs(v) if k in ("max_overshoot", "steady_state_error") else v
        worst = v[int(np.nanargmax(mag))]
        lines.append(f"{k:<26} {np.nanmedian(v):>12.5g} {np.nanpercentile(mag, 95):>12.5g} {worst:>12.5g}")
    lines.append(f"failure rate {r.failed.mean():.1%} ({int(r.failed.sum())} of {n}) against |overshoot| <= "
                 f"{sw.limit_overshoot_m} m, |SSE| <= {sw.limit_sse_m} m, sway p-p <= {sw.limit_sway_deg} deg "
                 "(p95 of overshoot and SSE are of magnitudes)")
    return "\n".join(lines)


def counterfactual_table(exp, base: SweepResult, progress=lambda name, done, total: None) -> str:
    """The failure rate with each factor of COUNTERFACTUALS removed on the same draws, and of the base
    run by the gust's start time: the sweep's failures explained by what removes them."""
    n = len(base.metrics)
    rows = [f"case {base.case}, the same {n} draws with one factor removed at a time:",
            f"{'change':<38} {'failure rate':>12} {'median sway p-p [deg]':>22}", "-" * 74]

    def row(name, r):
        sway = np.nanmedian([m.sway_peak_to_peak for m in r.metrics])
        rows.append(f"{name:<38} {r.failed.mean():>11.1%} {sway:>22.3g}")
    row("none", base)
    for name in COUNTERFACTUALS:
        row(name, run_sweep(exp, base.case, progress=lambda d, t, name=name: progress(name, d, t), remove=name))
    starts = np.array([p["gust_start"] for p in base.params])
    gusty = np.array([p["gust_force"] > 0 for p in base.params])
    edges = np.unique(np.round(np.linspace(exp.trajectory.t0, max(exp.trajectory.t0, exp.trajectory.duration - 1.0), 7)))
    rows.append("failure rate by the gust's start time (base run): " + ", ".join(
        f"[{a:g}, {b:g}) s {base.failed[sel].mean():.0%} of {int(sel.sum())}"
        for a, b in zip(edges[:-1], edges[1:]) if (sel := gusty & (starts >= a) & (starts < b)).any()))
    return "\n".join(rows)


def write_outputs(out: Path, r: SweepResult, exp, worst: int = 5) -> list[Path]:
    """sweep_case<N>.csv (every scenario: parameters and figures), the worst scenarios' TOML, plots."""
    from hil.config import to_toml
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    csv_path = out / f"sweep_case{r.case}.csv"
    with open(csv_path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow([*("scenario",) + PARAMETERS, *METRICS, "sway_settling_time", "failed"])
        for p, m, bad in zip(r.params, r.metrics, r.failed):
            w.writerow([p["scenario"], *(p[k] for k in PARAMETERS), *(getattr(m, k) for k in METRICS),
                        m.sway_settling_time, int(bad)])
    paths.append(csv_path)
    order = np.argsort([-m.sway_peak_to_peak if not math.isnan(m.sway_peak_to_peak) else 0 for m in r.metrics])
    for rank, j in enumerate(order[:worst], 1):
        cfg, _ = scenario(exp, r.params[j]["scenario"])
        path = out / f"worst_case{r.case}_{rank}_scenario{r.params[j]['scenario']}.toml"
        path.write_text(to_toml(cfg), encoding="utf-8")
        paths.append(path)
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return paths
    fig, ax = plt.subplots(2, 3, figsize=(12, 6.5))
    for a, k in zip(ax.flat, ("max_overshoot", "steady_state_error", "sway_peak_to_peak", "current_total_variation",
                              "current_hf_rms", "saturation_share")):
        a.hist([getattr(m, k) for m in r.metrics], bins=40)
        a.set_title(k, fontsize=9)
    fig.suptitle(f"case {r.case}: {len(r.metrics)} perturbed scenarios")
    fig.tight_layout()
    fig.savefig(out / f"sweep_case{r.case}_hist.png", dpi=80)
    plt.close(fig)
    fig, ax = plt.subplots(4, 4, figsize=(14, 12))
    sway = [m.sway_peak_to_peak for m in r.metrics]
    for a, k in zip(ax.flat, PARAMETERS):
        a.scatter([p[k] for p in r.params], sway, s=3, c=r.failed, cmap="coolwarm")
        a.set_xlabel(k, fontsize=8)
        a.set_ylabel("sway p-p [deg]", fontsize=8)
    for a in list(ax.flat)[len(PARAMETERS):]:
        a.axis("off")
    fig.tight_layout()
    fig.savefig(out / f"sweep_case{r.case}_scatter.png", dpi=80)
    plt.close(fig)
    paths += [out / f"sweep_case{r.case}_hist.png", out / f"sweep_case{r.case}_scatter.png"]
    return paths

