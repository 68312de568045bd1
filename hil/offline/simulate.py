"""Offline simulator: controller and plant in one process, no bus, deterministic.

The sequence per control period k (t = k dt) is the same one the bus runs in
lockstep: sensors sample the plant at t -> controller step -> drive applies the
command -> plant advances dt. Measurements and the applied current are quantised as the
configured device backends carry them (Device.measurement_model), so a lockstep run over the
bus is bit-identical to this one for every backend.
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from controller.base import Measurement
from controller.cases import PAPER_CASES, make_controller
from controller.trajectory import Trajectory
from drivers.device import measurement_model
from hil.config import ExperimentConfig
from hil.offline.effects import draws, split
from hil.offline.metrics import Metrics, compute_metrics
from runtime.row import COLUMNS, row_of
from virtual_rig.plant import CranePlant
from virtual_rig.sensors import PsdCamera



@dataclass
class RunResult:
    case: int
    data: dict[str, np.ndarray]
    metrics: Metrics


def run_offline(cfg: ExperimentConfig, case: int, plant: CranePlant | None = None) -> RunResult:
    """The case on the configured rig; `plant`: run on this one instead (e.g. an audited CranePlant
    of the same configuration, to read its energy balance afterwards)."""
    plant = plant or CranePlant(cfg.rig, cfg.disturbances)
    camera = PsdCamera(cfg.psd)
    camera.prime(plant.state.theta)
    traj = Trajectory(cfg.trajectory, cfg.controller.nominal)
    ctrl = make_controller(case, cfg.controller)
    dt, n = cfg.dt, cfg.n_steps
    rows = np.empty((n + 1, len(COLUMNS)))
    mm = measurement_model(cfg)     # what the configured device backends' frames can carry
    crank, sway, applied = mm["crank_angle"], mm["sway_angle"], mm["current"]
    st = plant.state
    eff = cfg.loop_effects
    stale, late = draws(eff, n + 1) if eff.active else (None, None)
    first, second = split(eff, dt)
    m_prev, i_prev = None, 0.0
    for k in range(n + 1):
        t = k * dt
        camera.update(t, st.theta)
        m = Measurement(crank(st.q), sway(camera.latest.angle_urad * 1e-6))
        if stale is not None:
            m, m_prev = (m_prev if stale[k] and m_prev is not None else m), m
        ref = traj.sample(t)
        out = ctrl.step(m, ref, dt)
        rows[k] = row_of(t, out, ref)
        if k < n:
            i = applied(out.current_cmd)
            if late is None:
                plant.step(i, dt)
            else:                          # the period in two parts: a late command drives only the second
                plant.step(i_prev if late[k] else i, first)
                plant.step(i, second)
            i_prev = i
    data = {c: rows[:, j] for j, c in enumerate(COLUMNS)}
    return RunResult(case, data, metrics_of(cfg, data))


def metrics_of(cfg: ExperimentConfig, data: dict[str, np.ndarray]) -> Metrics:
    tr = cfg.trajectory
    return compute_metrics(data["time"], data["position_error"], data["sway_angle"], data["current_cmd"],
                           tr.t0, tr.t_travel, cfg.controller.current_limit, cfg.metrics)


def figures_of(cfg: ExperimentConfig, runs: dict | None = None) -> dict:
    """The five cases and case 5 without its integral term (k_i = 0) run offline, as the figures the
    Section IV findings compare (hil/offline/findings.py); `runs`: {case: (data, metrics)} already run."""
    from hil.offline.findings import NO_INTEGRAL, CaseFigures
    tr = cfg.trajectory
    runs = dict(runs or {})
    no_i = replace(cfg, controller=replace(cfg.controller, smc=replace(cfg.controller.smc, k_i=0.0)))
    for key, c, conf in [(k, k, cfg) for k in PAPER_CASES] + [(NO_INTEGRAL, 5, no_i)]:
        if key not in runs:
            r = run_offline(conf, c)
            runs[key] = (r.data, r.metrics)
    return {k: CaseFigures.of(runs[k][0], runs[k][1], tr.t0, tr.t_travel, abs(tr.end_position - tr.start_position))
            for k in list(PAPER_CASES) + [NO_INTEGRAL]}
