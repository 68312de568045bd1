"""The paper's figures (Figs. 4-16) from recorded or simulated runs, with matplotlib (extra `plot`).

Per case (Figs. 8-13): command vs actual trolley position, position error, sway angle vs its
reference, sliding function, motor current with the current limit and the DOB's disturbance
estimate in amperes. Across cases: the trajectory (Figs. 4-7), then (Figs. 14-16) position error,
sway and current compared; the error and sway axes are symmetric-log (decade ticks) so a failing
case 1 (0.3 m) does not flatten cases 4-5 (sub-millimetre), and the currents get one panel each
(chattering cases would hide the others).
Every panel marks the arrival window Table II reads; a safety stop is a red line. `overlay`
draws two runs of one case on the same axes (real time vs offline).

`timing` puts the motor current over the loop's timing (timing.csv) with the cycles the host
held up marked: the cause of a current spike shows under it.

`figure_*` return matplotlib Figures (tests inspect them); `write_*` save PNGs and return their paths.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np


def _plt():
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def have_matplotlib() -> bool:
    try:
        _plt()
    except ImportError:
        return False
    return True


def _mark(ax, window, stop):
    ax.axvspan(*window, color="0.9", zorder=0, label="arrival window")
    if stop is not None:
        ax.axvline(stop, color="red", lw=1.0, label=f"safety stop {stop:.2f} s")
    ax.grid(True, lw=0.3)


def figure_case(case: int, d: dict[str, np.ndarray], cfg, window: tuple[float, float], stop: float | None = None,
                title: str | None = None):
    """Figs. 8-13 for one case: five panels sharing the time axis."""
    plt = _plt()
    t = d["time"]
    fig, ax = plt.subplots(5, 1, figsize=(8.5, 11), sharex=True)
    fig.suptitle(title or f"case {case}", fontsize=9 if title else None)
    ax[0].plot(t, d["trolley_position_cmd"], "k--", lw=0.8, label="command x_cmd")
    ax[0].plot(t, d["trolley_position"], lw=0.9, label="trolley_position x")
    ax[0].set_ylabel("position [m]")
    ax[1].plot(t, d["position_error"] * 1e3, lw=0.9)
    ax[1].set_ylabel("position error\ne_x = x - x_cmd [mm]")
    ax[2].plot(t, np.degrees(d["sway_angle_cmd"]), "k--", lw=0.8, label="reference")
    ax[2].plot(t, np.degrees(d["sway_angle"]), lw=0.9, label="sway_angle")
    ax[2].set_ylabel("sway angle [deg]")
    ax[3].plot(t, d["sliding"], lw=0.9)
    ax[3].set_ylabel("sliding function s_x")
    lim = cfg.controller.current_limit
    ax[4].plot(t, d["current_cmd"], lw=0.6, label="current_cmd")
    est = d["disturbance_estimate"] / cfg.controller.nominal.torque_per_amp
    if np.any(est != 0):
        ax[4].plot(t, est, lw=1.2, label="DOB estimate T^ / (G_r K_t~)")
    for s in (lim, -lim):
        ax[4].axhline(s, color="0.4", ls=":", lw=0.8)
    ax[4].set_ylabel("motor current [A]")
    ax[4].set_xlabel("time [s]")
    for a in ax:
        _mark(a, window, stop)
    for a in (ax[0], ax[2], ax[4]):
        a.legend(loc="best", fontsize=7)
    fig.tight_layout()
    return fig


def _label(key) -> str:
    return key if isinstance(key, str) else f"case {key}"


def _symlog_ticks(ax, linthresh: float, top: float) -> None:
    """Decades only (0, +-linthresh, +-10 linthresh, ...) up to `top`: symlog's default ticks overlap."""
    ticks, v = [0.0], linthresh
    while v <= top * 1.0001:
        ticks += [v, -v]
        v *= 10.0
    ax.set_yticks(sorted(ticks))
    ax.set_yticklabels([f"{t:g}" for t in sorted(ticks)])
    ax.minorticks_off()


def figure_compare(runs: dict, cfg, window: tuple[float, float], stops: dict | None = None):
    """The trajectory (Figs. 4-7: commanded position, velocity, acceleration, sway reference), then
    Figs. 14-16: position error and sway of all cases (symmetric-log axes), and one current panel per
    case. Keys are case numbers, or labels (str) when comparing recorded runs."""
    from controller.trajectory import Trajectory
    plt = _plt()
    stops = stops or {}
    n = len(runs)
    fig, ax = plt.subplots(4 + n, 1, figsize=(9, 8 + 1.3 * n), sharex=True,
                           gridspec_kw={"height_ratios": [1.4, 1.4, 2.4, 2.4] + [1] * n})
    t = next(iter(runs.values()))["time"]
    traj = Trajectory(cfg.trajectory, cfg.controller.nominal)
    refs = [traj.sample(float(k)) for k in t]
    ax[0].plot(t, [r.position for r in refs], "k", lw=1.0, label="x_cmd [m] (Fig. 4)")
    ax[0].plot(t, [r.velocity for r in refs], "C0", lw=1.0, label="x_cmd' [m/s] (Fig. 5)")
    ax[0].plot(t, [r.acceleration for r in refs], "C3", lw=1.0, label="x_cmd'' [m/s^2] (Fig. 6)")
    ax[0].set_ylabel("trajectory")
    ax[0].legend(loc="center right", fontsize=9)
    ax[1].plot(t, [np.degrees(r.sway) for r in refs], "k", lw=1.0)
    ax[1].set_ylabel("sway reference\n[deg] (Fig. 7)")
    for case, d in runs.items():
        ax[2].plot(d["time"], d["position_error"] * 1e3, lw=0.9, label=_label(case))
        ax[3].plot(d["time"], np.degrees(d["sway_angle"]), lw=0.9, label=_label(case))
    ax[2].set_yscale("symlog", linthresh=1.0)           # linear within +-1 mm, logarithmic beyond
    _symlog_ticks(ax[2], 1.0, max(float(np.abs(d["position_error"]).max()) * 1e3 for d in runs.values()))
    ax[2].set_ylabel("position error [mm]\n(symlog)")
    ax[3].set_yscale("symlog", linthresh=0.05)          # linear within the sway settling band
    _symlog_ticks(ax[3], 0.05, max(float(np.degrees(np.abs(d["sway_angle"])).max()) for d in runs.values()))
    ax[3].set_ylabel("sway angle [deg]\n(symlog)")
    handles, labels = ax[2].get_legend_handles_labels()
    fig.legend(handles, labels, loc="upper center", ncol=min(n, 7), fontsize=10, frameon=False)
    lim = cfg.controller.current_limit
    for a, (case, d) in zip(ax[4:], runs.items()):
        a.plot(d["time"], d["current_cmd"], lw=0.5)
        for s_ in (lim, -lim):
            a.axhline(s_, color="0.4", ls=":", lw=0.8)
        a.set_ylabel(f"{_label(case)}\n[A]", rotation=0, ha="right", va="center")
        a.set_ylim(-1.15 * lim, 1.15 * lim)
        a.set_yticks([-lim, 0.0, lim])                  # three ticks: stacked panels do not collide
    for i, a in enumerate(ax):
        case = list(runs)[i - 4] if i >= 4 else None
        _mark(a, window, stops.get(case) if case is not None else None)
    ax[-1].set_xlabel("time [s]")
    fig.tight_layout(rect=(0, 0, 1, 0.97))
    return fig


def figure_overlay(case: int, a: dict[str, np.ndarray], b: dict[str, np.ndarray], labels: tuple[str, str],
                   window: tuple[float, float], stop: float | None = None):
    """Two runs of one case on the same axes (e.g. real time over the bus vs the offline simulator)."""
    plt = _plt()
    fig, ax = plt.subplots(3, 1, figsize=(8.5, 7.5), sharex=True)
    fig.suptitle(f"case {case}: {labels[0]} vs {labels[1]}")
    for d, lab, style in ((b, labels[1], "k--"), (a, labels[0], "-")):
        ax[0].plot(d["time"], d["position_error"] * 1e3, style, lw=0.8, label=lab)
        ax[1].plot(d["time"], np.degrees(d["sway_angle"]), style, lw=0.8, label=lab)
        ax[2].plot(d["time"], d["current_cmd"], style, lw=0.5, label=lab)
    for a_, yl in zip(ax, ("position error [mm]", "sway angle [deg]", "motor current [A]")):
        a_.set_ylabel(yl)
        _mark(a_, window, stop)
    ax[0].legend(loc="best", fontsize=7)
    ax[-1].set_xlabel("time [s]")
    fig.tight_layout()
    return fig


def figure_timing(case: int, d: dict[str, np.ndarray], timing: dict[str, np.ndarray], cfg, window,
                  title: str, stop: float | None = None):
    """The current command over the loop's own timing (timing.csv): wake-up lateness, compute time
    and command->answer latency per cycle. Cycles the host held up (woke more than a period late)
    are marked on every panel, so a current spike after one shows its cause."""
    plt = _plt()
    t = d["time"]
    n = min(len(t), len(timing.get("cycle", [])))
    tt = t[:n]
    period_us = 1e6 / cfg.control_rate_hz
    jit = timing["wake_jitter_us"][:n]
    stalled = tt[np.nan_to_num(jit) > period_us]
    fig, ax = plt.subplots(3, 1, figsize=(8.5, 7.5), sharex=True)
    fig.suptitle(title, fontsize=9)
    ax[0].plot(t, d["current_cmd"], lw=0.6, label="current_cmd")
    for s in (cfg.controller.current_limit, -cfg.controller.current_limit):
        ax[0].axhline(s, color="0.4", ls=":", lw=0.8)
    ax[0].set_ylabel("motor current [A]")
    ax[1].semilogy(tt, np.maximum(jit, 1.0), lw=0.5, label="wake-up lateness")
    ax[1].axhline(period_us, color="0.4", ls=":", lw=0.8, label=f"one period ({period_us:g} us)")
    ax[1].set_ylabel("wake-up lateness [us]")
    ax[2].plot(tt, timing["compute_us"][:n], lw=0.5, label="compute")
    if "latency_us" in timing and np.isfinite(timing["latency_us"][:n]).any():
        ax[2].plot(tt, timing["latency_us"][:n], lw=0.5, label="command -> answer latency")
    ax[2].set_ylabel("time [us]")
    ax[2].set_xlabel("time [s]")
    for a in ax:
        _mark(a, window, stop)
        if len(stalled):
            a.vlines(stalled, 0, 1, transform=a.get_xaxis_transform(), colors="tab:red", lw=0.6, alpha=0.5,
                     label=f"host held the loop up ({len(stalled)} cycles)")
        a.legend(loc="upper right", fontsize=7)
    fig.tight_layout()
    return fig


def save_figure(fig, path: Path) -> Path:
    fig.savefig(path, dpi=90)
    _plt().close(fig)
    return path


def write_case_figures(out: Path, runs: dict[int, dict[str, np.ndarray]], cfg, window,
                       stops: dict[int, float | None] | None = None, titles: dict[int, str] | None = None) -> list[Path]:
    """fig_case<N>.png per case and, for several cases, fig_compare.png; [] without matplotlib."""
    if not have_matplotlib():
        return []
    stops, titles = stops or {}, titles or {}
    paths = [save_figure(figure_case(c, d, cfg, window, stops.get(c), titles.get(c)), out / f"fig_case{c}.png")
             for c, d in runs.items()]
    if len(runs) > 1:
        paths.append(save_figure(figure_compare(runs, cfg, window, stops), out / "fig_compare.png"))
    return paths


def write_overlay(path: Path, case: int, a, b, labels, window, stop=None) -> Path | None:
    if not have_matplotlib():
        return None
    return save_figure(figure_overlay(case, a, b, labels, window, stop), path)


def write_timing_figure(path: Path, *args, **kw) -> Path | None:
    if not have_matplotlib():
        return None
    return save_figure(figure_timing(*args, **kw), path)
