"""The virtual servo drive (virtual_rig/drive.py) with the plant: enable edge, current blocks at both
travel limits, and the quick-stop ramp + holding brake, tested against the physics."""
import dataclasses
import math

from drivers.protocol_v1.codec import DriveFlags, FaultCode, RigState
from hil.config import load_config
from virtual_rig.drive import DriveConfig, DriveModel
from virtual_rig.plant import CranePlant

ENABLE, QUICK_STOP, FAULT_RESET = int(DriveFlags.ENABLE), int(DriveFlags.QUICK_STOP), int(DriveFlags.FAULT_RESET)


def drive():
    return DriveModel(DriveConfig(), 0.1, 1.5)


def test_enable_needs_an_edge_so_a_restarted_drive_is_not_re_enabled_by_a_stream_of_enables():
    d = drive()
    for k in range(10):
        d.on_command(5.0, ENABLE, k, 0.001 * k)
    assert d.state == RigState.DISABLED and d.output(0.5, False) == 0.0
    d.on_command(0.0, 0, 10, 0.010)
    d.on_command(5.0, ENABLE, 11, 0.011)
    assert d.state == RigState.ENABLED and d.output(0.5, False) == 5.0
    d.fault(FaultCode.INJECTED)
    d.on_command(0.0, FAULT_RESET, 12, 0.012)           # the reset is the edge
    d.on_command(5.0, ENABLE, 13, 0.013)
    assert d.state == RigState.ENABLED


def test_current_into_either_travel_limit_is_blocked_but_away_from_it_is_not():
    d = drive()
    d.on_command(0.0, 0, 0, 0.0)
    for x, i, blocked in ((1.499, 5.0, True), (1.499, -5.0, False), (0.101, -5.0, True), (0.101, 5.0, False),
                          (0.8, 5.0, False)):
        d.on_command(i, ENABLE, 1, 0.0)
        assert (d.output(x, False) == 0.0) == blocked, (x, i)
        assert d.travel_limit == blocked


def run(plant, d, seconds, dt=0.001, enabled_current=None):
    traj = []
    for _ in range(round(seconds / dt)):
        i = d.output(plant.trolley_position, plant.state.at_stop, plant.state.q_dot, dt)
        plant.step(i, dt, brake=d.brake)
        traj.append((plant.trolley_position, plant.state.theta, plant.state.at_stop, d.brake, i))
    return traj


def test_after_a_disable_at_speed_the_drive_ramps_down_and_the_brake_holds_against_the_drag_torque():
    """The issue's case: the `paper` scenario's drag torque after the end of a run. Without a brake
    the trolley ends in the end stop at 3.3 m/s; with it, it stops within a few cm and stays."""
    exp = load_config()                                   # scenario `paper`: drag torque 0.85 N m
    assert exp.disturbances.actuator_torque > 0
    dist = dataclasses.replace(exp.disturbances, actuator_torque_start=0.0)
    for brake in (True, False):
        plant, d = CranePlant(exp.rig, dist), drive()
        d.on_command(0.0, 0, 0, 0.0)
        d.on_command(26.0, ENABLE, 1, 0.0)                # above the drag torque and the friction
        run(plant, d, 1.0)                                # moving now
        v0 = plant.trolley_velocity
        assert v0 > 0.2
        x0 = plant.trolley_position
        d.on_command(0.0, QUICK_STOP, 2, 2.0)
        if not brake:
            d.cfg = DriveConfig(quick_stop_gain=0.0, quick_stop_time_s=5.0, brake_rate=1e-9)
        traj = run(plant, d, 5.0)
        if not brake:
            assert any(s for _, _, s, _, _ in traj)       # the old behaviour: into the end stop
            continue
        t_brake = next(k for k, (_, _, _, b, _) in enumerate(traj) if b) * 0.001
        assert t_brake <= DriveConfig().quick_stop_time_s + 1e-9
        x_brake = traj[int(t_brake * 1000)][0]
        assert 0 < x_brake - x0 < v0 * t_brake             # it decelerated: less than coasting at v0
        assert not any(s for _, _, s, _, _ in traj)        # never reached an end stop
        assert {round(x, 9) for x, *_ in traj[int(t_brake * 1000):]} == {round(x_brake, 9)}   # held
        assert max(abs(i) for *_, i in traj) <= DriveConfig().current_limit
        # the load swings on about the held trolley as a free pendulum: its energy about the fixed
        # pivot no longer grows (only sway damping takes it), and the swing stays inside the sway limit
        m, l, g = exp.rig.load_mass, exp.rig.rope_length, exp.rig.gravity
        energy = []
        for _ in range(2000):
            plant.step(d.output(plant.trolley_position, plant.state.at_stop, plant.state.q_dot, 0.001), 0.001,
                       brake=d.brake)
            th, thd = plant.state.theta, plant.state.theta_dot
            energy.append(0.5 * m * l * l * thd * thd + m * g * l * (1 - math.cos(th)))
        assert max(energy) <= energy[0] * (1 + 1e-6) + 1e-12
        assert max(abs(th) for _, th, *_ in traj) < math.radians(exp.safety.sway_limit_deg)


def moving(scenario="nominal", current=15.0, seconds=0.5, cfg=None):
    """A plant and drive moving mid-travel after `seconds` at `current`."""
    exp = load_config(None, {"scenario": scenario})
    plant, d = CranePlant(exp.rig, exp.disturbances), DriveModel(cfg or DriveConfig(), 0.1, 1.5)
    d.on_command(0.0, 0, 0, 0.0)
    d.on_command(current, ENABLE, 1, 0.0)
    run(plant, d, seconds)
    return plant, d


def test_the_quick_stop_ramp_brakes_the_crank_on_its_time_constant_and_then_the_brake_holds():
    """i = -quick_stop_gain * q_dot: with the crank-axis inertia J_c, the crank rate decays as
    exp(-t / tau), tau = J_c / (quick_stop_gain K_t N) (~50 ms), so the brake engages on the rate
    (q_dot0 / brake_rate = e^(t / tau)), long before the time bound, and the trolley stops within about
    v0 tau, not the v0 * quick_stop_time_s it would coast."""
    plant, d = moving()
    v0, x0 = plant.trolley_velocity, plant.trolley_position
    assert 0.1 < v0 and 0.3 < x0 < 1.2
    d.on_command(0.0, QUICK_STOP, 2, 1.0)
    traj = run(plant, d, 0.5)
    k_brake = next(k for k, (_, _, _, b, _) in enumerate(traj) if b)
    t_brake = (k_brake + 1) * 0.001
    assert t_brake < 0.7 * d.cfg.quick_stop_time_s, t_brake
    assert all(i <= 0.0 for *_, i in traj[:k_brake]), "the ramp pushes the way the trolley moves"
    stop = traj[k_brake][0] - x0
    assert 0 < stop < 0.4 * v0 * d.cfg.quick_stop_time_s, (stop, v0)


def test_the_brake_engages_at_the_time_bound_when_the_ramp_cannot_stop_the_crank():
    """A crank the ramp does not slow (held at 1 rad/s, as against a load that drives it): the brake
    must still engage quick_stop_time_s after leaving ENABLED."""
    d = drive()
    d.on_command(0.0, 0, 0, 0.0)
    d.on_command(5.0, ENABLE, 1, 0.0)
    d.output(0.8, False, 1.0, 0.001)
    d.on_command(0.0, QUICK_STOP, 2, 0.001)
    k = 0
    while not d.brake and k < 2000:
        d.output(0.8, False, 1.0, 0.001)
        k += 1
    assert d.brake, "the brake never engaged"
    assert abs(k * 0.001 - d.cfg.quick_stop_time_s) <= 0.0015, k


def test_a_stop_that_still_carries_enable_does_not_arm_the_next_enable():
    """QUICK_STOP | ENABLE stops the drive; the ENABLE that follows is no edge (the previous command
    carried ENABLE too), so the drive stays disabled until a command without ENABLE."""
    d = drive()
    d.on_command(0.0, 0, 0, 0.0)
    d.on_command(5.0, ENABLE, 1, 0.001)
    assert d.state == RigState.ENABLED
    d.on_command(0.0, QUICK_STOP | ENABLE, 2, 0.002)
    assert d.state == RigState.DISABLED
    d.on_command(5.0, ENABLE, 3, 0.003)
    assert d.state == RigState.DISABLED
    d.on_command(0.0, 0, 4, 0.004)
    d.on_command(5.0, ENABLE, 5, 0.005)
    assert d.state == RigState.ENABLED


def test_the_current_is_clamped_to_the_drive_limit_both_ways():
    d = drive()
    d.on_command(0.0, 0, 0, 0.0)
    for cmd, expect in ((50.0, 30.0), (-50.0, -30.0), (-12.5, -12.5)):
        d.on_command(cmd, ENABLE, 1, 0.0)
        assert d.output(0.8, False) == expect
        assert d.current_limited == (abs(cmd) > 30.0)


def test_an_enabled_drive_at_an_end_stop_faults_and_latches():
    d = drive()
    d.on_command(0.0, 0, 0, 0.0)
    d.on_command(5.0, ENABLE, 1, 0.0)
    assert d.output(1.5, True) == 0.0
    assert d.state == RigState.FAULT and d.fault_code == FaultCode.TRAVEL_END_STOP
    d.on_command(0.0, 0, 2, 0.001)
    d.on_command(5.0, ENABLE, 3, 0.002)
    assert d.state == RigState.FAULT, "an end-stop fault cleared without FAULT_RESET"
