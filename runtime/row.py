"""The recorded row: one definition of what a control cycle records, in this order, shared by the
offline simulator, the control loop, the CSV, telemetry and the progress line (docs/telemetry.md)."""
from __future__ import annotations

COLUMNS = ("time", "trolley_position", "trolley_position_cmd", "position_error", "trolley_velocity",
           "sway_angle", "sway_angle_cmd", "sliding", "disturbance_estimate", "accel_ref", "current_cmd")
COL = {name: j for j, name in enumerate(COLUMNS)}     # readers index by name, never by number


def row_of(t: float, out, ref) -> tuple:
    """The row of one cycle at time `t` [s]: `out` a controller.base.ControlOutput, `ref` the
    controller.trajectory.Reference it was computed for."""
    return (t, out.trolley_position, ref.position, out.position_error, out.trolley_velocity,
            out.sway_angle, ref.sway, out.sliding, out.disturbance_estimate, out.accel_ref, out.current_cmd)
