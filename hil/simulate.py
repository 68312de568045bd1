"""Offline simulator: controller and plant in one process, no bus, deterministic.

The sequence per control period k (t = k dt) is the same one the bus runs in
lockstep: sensors sample the plant at t -> controller step -> drive applies the
command (quantised to the protocol's mA) -> plant advances dt.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from controller.base import Measurement
from controller.cases import make_controller
from controller.trajectory import Trajectory
from drivers.protocol_v1.codec import quantise_current
from hil.config import ExperimentConfig
from hil.metrics import Metrics, compute_metrics
from virtual_rig.plant import CranePlant
from virtual_rig.sensors import PsdCamera, measured_crank_angle

# Recorded columns: one name per concept, shared with the CSV, the bus recording and telemetry.
COLUMNS = ("time", "trolley_position", "trolley_position_cmd", "position_error", "trolley_velocity",
           "sway_angle", "sway_angle_cmd", "sliding", "disturbance_estimate", "accel_ref", "current_cmd")


@dataclass
class RunResult:
    case: int
    data: dict[str, np.ndarray]
    metrics: Metrics


def run_offline(cfg: ExperimentConfig, case: int) -> RunResult:
    plant = CranePlant(cfg.rig, cfg.disturbances)
    camera = PsdCamera(cfg.psd)
    traj = Trajectory(cfg.trajectory, cfg.controller.nominal)
    ctrl = make_controller(case, cfg.controller)
    dt, n = cfg.dt, cfg.n_steps
    rows = np.empty((n + 1, len(COLUMNS)))
    enc, st = cfg.encoder, plant.state
    for k in range(n + 1):
        t = k * dt
        camera.update(t, st.theta)
        m = Measurement(measured_crank_angle(enc, st.q), camera.latest.angle_urad * 1e-6)
        ref = traj.sample(t)
        out = ctrl.step(m, ref, dt)
        rows[k] = (t, out.trolley_position, ref.position, out.position_error, out.trolley_velocity,
                   out.sway_angle, ref.sway, out.sliding, out.disturbance_estimate, out.accel_ref,
                   out.current_cmd)
        if k < n:
            plant.step(quantise_current(out.current_cmd), dt)
    data = {c: rows[:, j] for j, c in enumerate(COLUMNS)}
    return RunResult(case, data, metrics_of(cfg, data))


def metrics_of(cfg: ExperimentConfig, data: dict[str, np.ndarray]) -> Metrics:
    tr = cfg.trajectory
    return compute_metrics(data["time"], data["position_error"], data["sway_angle"], data["current_cmd"],
                           tr.t0, tr.t_travel, (10.0, min(15.0, tr.duration)))
