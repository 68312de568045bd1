"""Named scenarios: the rig's true parameters and disturbances, as overrides of the defaults.

`paper` is chosen so the five cases meet the conditions Section IV describes (docs/scenarios.md
gives the reasoning, the figures and which findings hold):
  * the rig is heavier and more damped than the nominal model (m_x 3.5 vs 3.0 kg,
    d_vx 3.0 vs 2.5 kg/s), and its crank-axis inertia J_m N^2 + (m_x+m) J(q)^2
    varies with q while the nominal M~ is a constant;
  * a rail that sticks: Karnopp stick-slip with a Stribeck curve, 6 N kinetic rising to
    10 N at breakaway (v_s = 30 mm/s), so a trolley short of authority stalls with its
    load swinging (case 1), and nothing creeps under a force below 10 N;
  * a drag torque of 0.85 N m on the motor shaft from t = 1 s (e.g. a dragging
    brake or cable carrier): about 21 A at the crank. That is more than case 1's
    switching term eta_x can supply (10.5-18.1 A along the travel) and less than
    case 2's 2 eta_x: the paper's "switching gain not high enough to compensate
    the external disturbance".
"""
from __future__ import annotations

from controller.errors import ConfigError

_PAPER = {
    "rig": {
        "trolley_mass": 3.5,
        "trolley_damping": 3.0,
        "friction_model": "stick_slip",
        "coulomb_friction": 6.0,
        "static_friction": 10.0,
        "stribeck_velocity": 0.03,
    },
    "disturbances": {
        "actuator_torque": 0.85,
        "actuator_torque_start": 1.0,
    },
}

SCENARIOS: dict[str, dict[str, dict]] = {
    "nominal": {},
    "paper": _PAPER,
    # `paper` made harder (issue 12): +50 % load, the rail's friction doubled, a 2 N gust on the load
    # in the arrival phase, 3 ms of camera latency
    "strong-disturbance": {
        "rig": {**_PAPER["rig"], "load_mass": 1.5, "coulomb_friction": 9.0, "static_friction": 15.0},
        "disturbances": {**_PAPER["disturbances"], "wind": "gust", "wind_force": 2.0, "wind_start": 7.0,
                         "wind_duration": 1.0},
        "psd": {"latency_s": 0.003},
    },
}


def scenario_overrides(name: str) -> dict[str, dict]:
    try:
        return SCENARIOS[name]
    except KeyError:
        raise ConfigError(f"scenario = {name!r}: unknown scenario, choose one of {sorted(SCENARIOS)}") from None
