"""The recorded row: one definition of what a control cycle records, in this order, shared by the
offline simulator, the control loop, the CSV, telemetry and the progress line (docs/telemetry.md)."""
from __future__ import annotations

COLUMNS = ("time", "trolley_position", "trolley_position_cmd", "position_error", "trolley_velocity",
           "sway_angle", "sway_angle_cmd", "sliding", "disturbance_estimate", "accel_ref", "current_cmd")
COL = {name: j for j, name in enumerate(COLUMNS)}     # readers index by name, never by number
# unit and meaning of each column (docs/telemetry.md's table; MCAP schemas carry them)
UNITS = {
    "time": ("s", "experiment time = cycle x period"),
    "trolley_position": ("m", "measured trolley position x (encoder via eq. 12)"),
    "trolley_position_cmd": ("m", "commanded trolley position x_cmd (LSPB)"),
    "position_error": ("m", "e_x = x - x_cmd"),
    "trolley_velocity": ("m/s", "the controller's estimate of x_dot"),
    "sway_angle": ("rad", "sway angle theta from the PSD camera"),
    "sway_angle_cmd": ("rad", "sway reference theta_cmd"),
    "sliding": ("-", "sliding function s_x (eq. 23; 0 for case 3)"),
    "disturbance_estimate": ("N m", "DOB disturbance torque estimate T_dis^ (eq. 32), 0 without DOB"),
    "accel_ref": ("m/s^2", "trolley acceleration reference after any filter"),
    "current_cmd": ("A", "motor current command sent to the drive"),
}
assert tuple(UNITS) == COLUMNS

# The per-cycle timing row (timing.csv, MCAP /crane/timing); NaN where not measured. The five phases
# add up to compute_us (docs/performance.md's budget table).
TIMING_UNITS = {
    "cycle": ("-", "control cycle number"),
    "wake_jitter_us": ("us", "wake-up lateness of the cycle"),
    "compute_us": ("us", "cycle compute time, wake-up to the end of the cycle"),
    "latency_us": ("us", "command -> answer latency"),
    "poll_us": ("us", "phase 1: drain the bus, route each frame to its device"),
    "check_us": ("us", "phase 2: the Reading of all devices and the safety supervisor"),
    "controller_us": ("us", "phase 3: the reference and controller.step()"),
    "command_us": ("us", "phase 4: encode and send the drive command"),
    "observe_us": ("us", "phase 5: the recorded row to the recording and telemetry"),
    # the cycle's wake-up on the wall clock: what lines frames and events up with their cycle (MCAP
    # export; in lockstep a cycle's wall time and its experiment time differ)
    "wall_clock": ("s", "UNIX time (UTC) at the cycle's wake-up"),
}
TIMING_COLUMNS = tuple(TIMING_UNITS)
PHASES = ("poll_us", "check_us", "controller_us", "command_us", "observe_us")
assert set(PHASES) <= set(TIMING_COLUMNS)


def row_schema() -> dict:
    """The JSON Schema of one telemetry/MCAP row message: `cycle`, the columns with their units, `saturated`."""
    props = {"cycle": {"type": "integer", "description": "control cycle number"}}
    for k, (unit, meaning) in UNITS.items():
        props[k] = {"type": "number", "unit": unit, "description": f"{meaning} [{unit}]"}
    props["saturated"] = {"type": "boolean", "description": "the command hit the current limit"}
    return {"title": "crane_hil.Row", "type": "object", "properties": props}


def row_of(t: float, out, ref) -> tuple:
    """The row of one cycle at time `t` [s]: `out` a controller.base.ControlOutput, `ref` the
    controller.trajectory.Reference it was computed for."""
    return (t, out.trolley_position, ref.position, out.position_error, out.trolley_velocity,
            out.sway_angle, ref.sway, out.sliding, out.disturbance_estimate, out.accel_ref, out.current_cmd)
