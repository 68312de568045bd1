"""The overhead-crane rig as a plant: motor, gear, crank-slider linkage, trolley and pendulum.

One Lagrangian in the generalised coordinates (q, theta) gives the whole model,
so with damping and friction at zero and no current the mechanical energy is
conserved (tests/virtual_rig/test_plant.py checks it).

| state    | meaning                           | unit  | range                          |
|----------|-----------------------------------|-------|--------------------------------|
| q        | crank angle (motor angle / N)     | rad   | end stops at travel_min/max    |
| q_dot    | crank angular velocity            | rad/s |                                |
| theta    | sway angle of the load            | rad   | (-pi/2, pi/2) in practice      |
| theta_dot| sway angular velocity             | rad/s |                                |

| input    | meaning                           | unit  |
|----------|-----------------------------------|-------|
| current  | motor current (after the drive)   | A     |
| brake    | holding brake on the crank        | bool  |

With the brake on, the crank is held (q_dot = 0) and only the pendulum moves, about a fixed
trolley: m l^2 theta_ddot = l cos(theta) F_wind - c_sway theta_dot - m g l sin(theta).

Kinematics: x = fw(q) (eq. 12), x_dot = J(q) q_dot (eq. 15); the load is at
(x + l sin theta, -l cos theta).

    T = 1/2 (J_m N^2 + (m_x + m) J^2) q_dot^2 + m l cos(theta) J q_dot theta_dot + 1/2 m l^2 theta_dot^2
    V = m g l (1 - cos theta)

Euler-Lagrange with the generalised forces
    Q_q     = N (K_t I - T_dis) - N^2 D q_dot + J (F_trolley + F_wind)   (eqs. 6-11 at the crank)
    Q_theta = l cos(theta) F_wind - c_sway theta_dot
gives, in x-terms, exactly the paper's eqs. (1)-(2) plus the actuator
dynamics (6)-(11). Integrator: classical RK4 with a fixed sub-step `physics_dt`;
disturbances are held constant over one sub-step.

Rail friction F_trolley, `friction_model`:
  * "smooth": -d_vx x_dot - F_k(|x_dot|) tanh(x_dot / v_eps): viscous plus smoothed Coulomb (with
    F_s > F_c the Stribeck peak below), no stick: under any force it creeps (docs/scenarios.md).
  * "stick_slip" (Karnopp's stick/slip switch with a Stribeck curve): a mode in the state.
    Stuck: x_dot = 0 exactly, and the rail holds whatever force F_hold keeps the trolley still
    (the drive, the drag torque, the swinging load's reaction) while |F_hold| <= F_s; the load
    swings about the held trolley (the braked equations). Slipping: -d_vx x_dot - sgn F_k(|x_dot|),
    F_k(v) = F_c + (F_s - F_c) exp(-(v / v_s)^2), sgn the direction of motion. Both switches are
    events located inside the sub-step (regula falsi on its length, each trial one RK4 step): the
    stop, where x_dot reaches zero (then stuck if |F_hold| <= F_s there, else it reverses), and the
    breakaway, where |F_hold| reaches F_s. So the friction never pushes past zero velocity, the rail
    never holds more than F_s, there is no creep under a force below F_s, no chattering at rest, and
    the motion and the energy balance converge at RK4's order (tests/virtual_rig/test_plant.py).

Impacts (the brake, an end stop, the rail stopping the trolley) are impulses on the crank alone:
they keep the load's generalised momentum m12 q_dot + m22 theta_dot, so theta_dot gains
(m12 / m22) q_dot, and take 1/2 (m11 - m12^2 / m22) q_dot^2 of kinetic energy (`impact_loss`).
With `audit`, the work of the non-conservative forces (Q_q q_dot + Q_theta theta_dot) is integrated
by the same RK4 stages (`work`): energy() - energy at reset = work - impact_loss, to RK4's accuracy.
"""
from __future__ import annotations

import math
import random
from dataclasses import dataclass

from controller.errors import require
from controller.linkage import Linkage


@dataclass(frozen=True)
class RigParams:
    """True physical parameters of the rig (what the controller's nominal model only approximates)."""

    l1: float = 0.77                 # crank length [m]
    l2: float = 0.8                  # connecting-rod length [m]
    trolley_mass: float = 3.0        # m_x [kg]
    load_mass: float = 1.0           # m [kg]
    rope_length: float = 0.64        # l [m]
    gravity: float = 9.807           # g [m/s^2]
    trolley_damping: float = 2.5     # d_vx [N s/m]
    friction_model: str = "smooth"   # rail friction: "smooth" (tanh Coulomb) or "stick_slip" (module docstring)
    coulomb_friction: float = 0.0    # F_c [N]: kinetic (Coulomb) friction on the trolley
    friction_velocity: float = 0.01  # v_eps [m/s] of the tanh-smoothed Coulomb friction ("smooth")
    static_friction: float = 0.0     # F_s [N]: breakaway force, >= F_c ("stick_slip")
    stribeck_velocity: float = 0.01  # v_s [m/s]: the Stribeck drop from F_s to F_c ("stick_slip")
    sway_damping: float = 0.0        # c_sway [N m s/rad] on the rope joint
    motor_inertia: float = 1.0e-4    # J_m [kg m^2] at the motor shaft
    motor_damping: float = 1.0e-4    # D [N m s/rad] at the motor shaft
    torque_constant: float = 0.0412  # K_t [N m/A] at the motor shaft
    gear_ratio: float = 50.0         # N: motor turns per crank turn
    travel_min: float = 0.1          # end stop [m]
    travel_max: float = 1.5          # end stop [m]
    initial_position: float = 0.3    # trolley position at reset [m]
    initial_sway: float = 0.0        # sway angle at reset [rad]
    physics_dt: float = 0.001        # integrator sub-step [s]

    def __post_init__(self) -> None:
        Linkage(self.l1, self.l2)  # validates l1, l2
        for name in ("trolley_mass", "load_mass", "rope_length", "gravity", "motor_inertia",
                     "torque_constant", "gear_ratio", "physics_dt", "friction_velocity"):
            v = getattr(self, name)
            require(math.isfinite(v) and v > 0, name, v, "must be a finite number > 0")
        require(self.friction_model in ("smooth", "stick_slip"), "friction_model", self.friction_model,
                "must be 'smooth' or 'stick_slip'")
        require(math.isfinite(self.stribeck_velocity) and self.stribeck_velocity > 0, "stribeck_velocity",
                self.stribeck_velocity, "must be a finite number > 0")
        require(self.static_friction == 0 or self.static_friction >= self.coulomb_friction, "static_friction",
                self.static_friction, f"must be 0 or >= coulomb_friction = {self.coulomb_friction} N (breakaway >= kinetic)")
        for name in ("trolley_damping", "coulomb_friction", "sway_damping", "motor_damping", "static_friction"):
            v = getattr(self, name)
            require(math.isfinite(v) and v >= 0, name, v, "must be a finite number >= 0")
        lo, hi = self.l2 - self.l1, self.l2 + self.l1
        require(lo < self.travel_min < self.travel_max < hi, "travel_min/travel_max",
                (self.travel_min, self.travel_max), f"need {lo:.3f} < travel_min < travel_max < {hi:.3f} m")
        require(self.travel_min <= self.initial_position <= self.travel_max, "initial_position",
                self.initial_position, "must lie between travel_min and travel_max")
        require(abs(self.initial_sway) < math.pi / 2, "initial_sway", self.initial_sway, "must be within +-pi/2 rad")
        require(self.physics_dt <= 0.002, "physics_dt", self.physics_dt, "must be <= 2 ms for RK4 accuracy")
        if self.friction_model == "smooth":
            # near rest the tanh law is a viscous damper of slope F_peak / v_eps; RK4 is stable for
            # h c / m < 2.78 on a real pole (m: the trolley and the load, the motor only adds inertia)
            slope = max(self.coulomb_friction, self.static_friction) / self.friction_velocity
            stiff = slope * self.physics_dt / (self.trolley_mass + self.load_mass)
            require(stiff < 2.5, "friction_velocity", self.friction_velocity,
                    f"too small for the friction force and physics_dt: the smoothed friction is a damper of "
                    f"{slope:.0f} N s/m near rest, which RK4 cannot integrate at {self.physics_dt} s "
                    f"(h c / m = {stiff:.2f} >= 2.5); raise it, lower physics_dt, or use friction_model = 'stick_slip'")

    @property
    def linkage(self) -> Linkage:
        return Linkage(self.l1, self.l2)


@dataclass(frozen=True)
class DisturbanceConfig:
    """Disturbances the rig applies on top of its true dynamics."""

    actuator_torque: float = 0.0        # T_dis [N m] at the motor shaft, eq. (6)
    actuator_torque_start: float = 0.0  # time it appears [s]
    wind: str = "none"                  # none | step | gust | noise : horizontal force on the load
    wind_force: float = 0.0             # step/gust amplitude, or noise standard deviation [N]
    wind_start: float = 0.0             # [s]
    wind_duration: float = 1.0          # gust length [s]
    wind_bandwidth: float = 2.0         # noise: first-order bandwidth [rad/s]
    seed: int = 1

    def __post_init__(self) -> None:
        require(self.wind in ("none", "step", "gust", "noise"), "wind", self.wind,
                "must be one of none, step, gust, noise")
        require(self.wind_duration > 0, "wind_duration", self.wind_duration, "must be > 0 s")
        require(self.wind_bandwidth > 0, "wind_bandwidth", self.wind_bandwidth, "must be > 0 rad/s")
        require(self.wind_force >= 0 or self.wind != "noise", "wind_force", self.wind_force,
                "a noise standard deviation must be >= 0 N")


@dataclass
class PlantState:
    t: float = 0.0          # simulation time [s]
    q: float = 0.0          # crank angle [rad]
    q_dot: float = 0.0      # [rad/s]
    theta: float = 0.0      # sway angle [rad]
    theta_dot: float = 0.0  # [rad/s]
    wind: float = 0.0       # current wind force on the load [N]
    at_stop: bool = False   # the trolley is against an end stop
    stuck: bool = True      # "stick_slip": the rail holds the trolley still (mode of the friction model)
    work: float = 0.0       # work of the non-conservative forces since reset [J] (with `audit`; module docstring)
    impact_loss: float = 0.0  # kinetic energy taken by end-stop, brake and rail-stop impacts [J]


class CranePlant:
    """Pure plant: `reset()`, then `step(current, dt)`; no clocks, no I/O."""

    def __init__(self, params: RigParams, disturbances: DisturbanceConfig | None = None, audit: bool = False):
        self.p = params
        self.audit = audit  # integrate the forces' work alongside the state (state.work): energy balance
        self.d = disturbances or DisturbanceConfig()
        self.linkage = params.linkage
        self.q_min = self.linkage.crank_angle(params.travel_min)
        self.q_max = self.linkage.crank_angle(params.travel_max)
        p = params
        N = p.gear_ratio
        # Constants of _accel, bound once (the integrator calls it 4x per sub-step).
        self._k = (p.l1, p.l1 ** 2, p.l2 ** 2, p.load_mass, p.rope_length, N, p.trolley_mass + p.load_mass,
                   p.motor_inertia * N * N, p.torque_constant, N * N * p.motor_damping, p.trolley_damping,
                   p.coulomb_friction, p.friction_velocity, p.sway_damping, p.load_mass * p.gravity)
        self._stick_slip = p.friction_model == "stick_slip"
        self._stribeck = 0.0 if self._stick_slip else max(0.0, p.static_friction - p.coulomb_friction)
        self.state = PlantState()
        self.reset()

    def reset(self) -> PlantState:
        self._rng = random.Random(self.d.seed)
        self._noise = 0.0
        self.state = PlantState(q=self.linkage.crank_angle(self.p.initial_position), theta=self.p.initial_sway)
        return self.state

    # --- derived quantities -------------------------------------------------
    @property
    def trolley_position(self) -> float:
        return self.linkage.position(self.state.q)

    @property
    def trolley_velocity(self) -> float:
        return self.linkage.jacobian(self.state.q) * self.state.q_dot

    def energy(self) -> float:
        """Total mechanical energy T + V [J]."""
        p, s = self.p, self.state
        J = self.linkage.jacobian(s.q)
        m11 = p.motor_inertia * p.gear_ratio ** 2 + (p.trolley_mass + p.load_mass) * J * J
        m12 = p.load_mass * p.rope_length * math.cos(s.theta) * J
        m22 = p.load_mass * p.rope_length ** 2
        kin = 0.5 * m11 * s.q_dot ** 2 + m12 * s.q_dot * s.theta_dot + 0.5 * m22 * s.theta_dot ** 2
        return kin + p.load_mass * p.gravity * p.rope_length * (1.0 - math.cos(s.theta))

    # --- disturbances -------------------------------------------------------
    def _wind_at(self, t: float, h: float) -> float:
        d = self.d
        if d.wind == "none" or t < d.wind_start:
            return 0.0
        if d.wind == "step":
            return d.wind_force
        if d.wind == "gust":
            u = (t - d.wind_start) / d.wind_duration
            return 0.5 * d.wind_force * (1.0 - math.cos(2.0 * math.pi * u)) if u < 1.0 else 0.0
        # Ornstein-Uhlenbeck noise with stationary standard deviation wind_force.
        a = math.exp(-d.wind_bandwidth * h)
        self._noise = a * self._noise + d.wind_force * math.sqrt(1.0 - a * a) * self._rng.gauss(0.0, 1.0)
        return self._noise

    def _torque_dis_at(self, t: float) -> float:
        return self.d.actuator_torque if t >= self.d.actuator_torque_start else 0.0

    # --- dynamics -----------------------------------------------------------
    def _accel(self, q, qd, th, thd, current, t_dis, f_wind, sgn=0.0):
        """(q_ddot, theta_ddot) from the Euler-Lagrange equations (module docstring); `sgn` (+-1) is the
        slipping direction of the stick-slip rail, held over the sub-step (unused by the smooth model)."""
        l1, l1sq, l2sq, m, l, N, mt, jeq, kt, nnd, _, _, _, csw, mg = self._k
        c, s = math.cos(q), math.sin(q)
        r2 = l2sq - l1sq * c * c
        r = math.sqrt(r2)
        J = l1 * c + l1sq * s * c / r                                      # eq. 13 (corrected)
        Jq = -l1 * s + l1sq * ((c * c - s * s) / r - l1sq * s * s * c * c / (r2 * r))
        cth, sth = math.cos(th), math.sin(th)
        f_trolley = self._rail_friction(J * qd, sgn)
        q_force = N * (kt * current - t_dis) - nnd * qd + J * (f_trolley + f_wind)
        m11 = jeq + mt * J * J
        m12 = m * l * cth * J
        m22 = m * l * l
        rhs1 = q_force - mt * J * Jq * qd * qd + m * l * sth * J * thd * thd
        rhs2 = l * cth * f_wind - csw * thd - m * l * cth * Jq * qd * qd - mg * l * sth
        det = m11 * m22 - m12 * m12
        return (rhs1 * m22 - m12 * rhs2) / det, (m11 * rhs2 - m12 * rhs1) / det

    def _rail_friction(self, xd: float, sgn: float) -> float:
        """F_trolley [N] at trolley speed xd [m/s] (module docstring): viscous and Coulomb friction, with
        the Stribeck peak on the stick-slip rail (slipping direction `sgn`), tanh-smoothed otherwise."""
        dvx, fc = self._k[10], self._k[11]
        if self._stick_slip:
            v = xd / self.p.stribeck_velocity
            return -dvx * xd - sgn * (fc + (self.p.static_friction - fc) * math.exp(-v * v))
        if self._stribeck:
            v = xd / self.p.stribeck_velocity
            fc = fc + self._stribeck * math.exp(-v * v)                    # static peak at rest
        return -dvx * xd - fc * math.tanh(xd / self._k[12])

    def hold_force(self, q, th, thd, current, t_dis, f_wind) -> float:
        """The rail force [N] that keeps the trolley at rest (q_dot = q_ddot = 0): from the q
        equation with q_ddot = 0 and theta_ddot from the braked pendulum, m12 thdd = Q_q + J F."""
        l1, l1sq, l2sq, m, l, N, mt, jeq, kt, nnd, dvx, fc, veps, csw, mg = self._k
        c, s = math.cos(q), math.sin(q)
        J = l1 * c + l1sq * s * c / math.sqrt(l2sq - l1sq * c * c)
        cth, sth = math.cos(th), math.sin(th)
        rhs1 = N * (kt * current - t_dis) + J * f_wind + m * l * sth * J * thd * thd
        thdd = (l * cth * f_wind - csw * thd - mg * l * sth) / (m * l * l)
        return (m * l * cth * J * thdd - rhs1) / J

    def _accel_braked(self, q, qd, th, thd, current, t_dis, f_wind, sgn=0.0):
        """(0, theta_ddot) with the crank held by the brake (module docstring)."""
        m, l, csw, mg = self._k[3], self._k[4], self._k[13], self._k[14]
        return 0.0, (l * math.cos(th) * f_wind - csw * thd - mg * l * math.sin(th)) / (m * l * l)

    def _power(self, q, qd, th, thd, current, t_dis, f_wind, sgn, held):
        """Power [W] of the non-conservative generalised forces, Q_q q_dot + Q_theta theta_dot
        (module docstring); with the crank held its constraint force does no work."""
        l1, l1sq, l2sq, m, l, N, mt, jeq, kt, nnd, _, _, _, csw, mg = self._k
        p_theta = (l * math.cos(th) * f_wind - csw * thd) * thd
        if held:
            return p_theta
        c, s = math.cos(q), math.sin(q)
        J = l1 * c + l1sq * s * c / math.sqrt(l2sq - l1sq * c * c)
        xd = J * qd
        return p_theta + (N * (kt * current - t_dis) - nnd * qd) * qd + (self._rail_friction(xd, sgn) + f_wind) * xd

    def _rk4(self, acc, y, h, current, td, fw, sgn=0.0, held=False):
        """One classical RK4 step of length h from y = (q, q_dot, theta, theta_dot) with the inputs
        (current, t_dis, f_wind, sgn) held; returns the new y and, when audited, the work [J] of the
        non-conservative forces over the step (the same RK4 stages on dW/dt = power)."""
        q, qd, th, thd = y
        h2 = 0.5 * h
        a1, b1 = acc(q, qd, th, thd, current, td, fw, sgn)
        q2, qd2, th2, thd2 = q + h2 * qd, qd + h2 * a1, th + h2 * thd, thd + h2 * b1
        a2, b2 = acc(q2, qd2, th2, thd2, current, td, fw, sgn)
        q3, qd3, th3, thd3 = q + h2 * qd2, qd + h2 * a2, th + h2 * thd2, thd + h2 * b2
        a3, b3 = acc(q3, qd3, th3, thd3, current, td, fw, sgn)
        q4, qd4, th4, thd4 = q + h * qd3, qd + h * a3, th + h * thd3, thd + h * b3
        a4, b4 = acc(q4, qd4, th4, thd4, current, td, fw, sgn)
        out = (q + h * (qd + h * (a1 + a2 + a3) / 6.0), qd + h * (a1 + 2.0 * a2 + 2.0 * a3 + a4) / 6.0,
               th + h * (thd + h * (b1 + b2 + b3) / 6.0), thd + h * (b1 + 2.0 * b2 + 2.0 * b3 + b4) / 6.0)
        if not self.audit:
            return out, 0.0
        pw = self._power
        w = h / 6.0 * (pw(q, qd, th, thd, current, td, fw, sgn, held) + 2.0 * pw(q2, qd2, th2, thd2, current, td, fw, sgn, held)
                       + 2.0 * pw(q3, qd3, th3, thd3, current, td, fw, sgn, held)
                       + pw(q4, qd4, th4, thd4, current, td, fw, sgn, held))
        return out, w

    def _halt(self, y):
        """y with the crank stopped by an impulse on it alone (brake, end stop, the rail sticking):
        the load's generalised momentum m12 q_dot + m22 theta_dot is kept, so theta_dot gains
        (m12 / m22) q_dot; returns the new y and the kinetic energy the impact took,
        1/2 (m11 - m12^2 / m22) q_dot^2 [J]."""
        q, qd, th, thd = y
        if qd == 0.0:
            return y, 0.0
        l1, l1sq, l2sq, m, l, N, mt, jeq = self._k[:8]
        c, s = math.cos(q), math.sin(q)
        J = l1 * c + l1sq * s * c / math.sqrt(l2sq - l1sq * c * c)
        m11, m12, m22 = jeq + mt * J * J, m * l * math.cos(th) * J, m * l * l
        return (q, 0.0, th, thd + m12 / m22 * qd), 0.5 * (m11 - m12 * m12 / m22) * qd * qd

    def _locate(self, g, advance, y, h):
        """The first point in [0, h] where the event function g (of the state) reaches >= 0, given
        g(y) < 0 <= g(advance(y, h)): Illinois regula falsi on the step length, each trial one RK4
        step from y. Returns (tau, the state there, its work) with g >= 0 there, tau to ~1e-12 h."""
        a, ga = 0.0, g(y)
        b = h
        yb, wb = advance(y, h)
        gb = g(yb)
        side = 0
        for _ in range(60):
            if b - a <= 1e-12 * h:
                break
            c = b - gb * (b - a) / (gb - ga)
            if not a < c < b:
                c = 0.5 * (a + b)
            yc, wc = advance(y, c)
            gc = g(yc)
            if gc >= 0.0:
                b, yb, wb, gb = c, yc, wc, gc
                if side == 1:
                    ga *= 0.5
                side = 1
            else:
                a, ga = c, gc
                if side == -1:
                    gb *= 0.5
                side = -1
        return b, yb, wb

    def _rail_substep(self, y, h, stuck, current, td, fw):
        """One sub-step on the stick-slip rail, split at its events: a stop (the trolley's velocity
        reaching zero while it slips) and a breakaway (|F_hold| reaching F_s while it is stuck), each
        located inside the sub-step (`_locate`), so the friction direction never outlives the motion
        and the rail never holds more than F_s. Returns (y, stuck, work, impact loss)."""
        f_s, hold, rk4 = self.p.static_friction, self.hold_force, self._rk4
        braked, free = self._accel_braked, self._accel
        work = lost = 0.0
        left = h
        for _ in range(8):                      # at most a few mode changes in one sub-step
            if stuck:
                y1, w1 = rk4(braked, y, left, current, td, fw, 0.0, True)
                if abs(hold(y1[0], y1[2], y1[3], current, td, fw)) <= f_s:
                    return y1, True, work + w1, lost

                def g(yy):
                    return abs(hold(yy[0], yy[2], yy[3], current, td, fw)) - f_s
                if g(y) < 0.0:
                    tau, y, w1 = self._locate(g, lambda y0, dt: rk4(braked, y0, dt, current, td, fw, 0.0, True), y, left)
                else:
                    tau, w1 = 0.0, 0.0
                work, left, stuck = work + w1, left - tau, False
                if left <= 0.0:
                    return y, stuck, work, lost
            qd = y[1]
            if qd != 0.0:
                sgn = 1.0 if qd > 0 else -1.0
            else:
                sgn = -1.0 if hold(y[0], y[2], y[3], current, td, fw) > 0 else 1.0
            y1, w1 = rk4(free, y, left, current, td, fw, sgn)
            if y1[1] * sgn > 0.0:
                return y1, False, work + w1, lost
            if qd * sgn > 0.0:
                tau, y, w1 = self._locate(lambda yy: -yy[1] * sgn,
                                          lambda y0, dt: rk4(free, y0, dt, current, td, fw, sgn), y, left)
            else:                               # broke away at rest and came back to rest in the same sub-step
                tau, y = left, y1
            y, dl = self._halt(y)                # the residual velocity of the located stop, ~1e-12 of a step's
            work, lost, left = work + w1, lost + dl, left - tau
            stuck = abs(hold(y[0], y[2], y[3], current, td, fw)) <= f_s
            if left <= 0.0:
                return y, stuck, work, lost
        y1, w1 = rk4(braked if stuck else free, y, left, current, td, fw, 0.0 if stuck else sgn, stuck)
        return y1, stuck, work + w1, lost

    def step(self, current: float, dt: float, brake: bool = False) -> PlantState:
        """Advance by dt [s] with the motor current held at `current` [A] (zero-order hold); with
        `brake` the crank is held still and the current has no effect."""
        s = self.state
        n = max(1, int(math.ceil(dt / self.p.physics_dt - 1e-9)))
        h = dt / n
        y = (s.q, s.q_dot, s.theta, s.theta_dot)
        t, stuck, work, lost = s.t, s.stuck, s.work, s.impact_loss
        if brake:
            y, dl = self._halt(y)
            lost += dl
        hit_stop = False
        for _ in range(n):
            td = self._torque_dis_at(t)
            fw = self._wind_at(t, h)
            if brake:
                y, w = self._rk4(self._accel_braked, y, h, current, td, fw, 0.0, True)
            elif not self._stick_slip:
                y, w = self._rk4(self._accel, y, h, current, td, fw)
            else:
                y, stuck, w, dl = self._rail_substep(y, h, stuck, current, td, fw)
                lost += dl
            work += w
            t += h
            q = y[0]
            if q < self.q_min or q > self.q_max:   # inelastic end stop
                q = min(max(q, self.q_min), self.q_max)
                y = (q,) + y[1:]
                if (q == self.q_min and y[1] < 0) or (q == self.q_max and y[1] > 0):
                    y, dl = self._halt(y)
                    lost += dl
                hit_stop = True
            s.wind = fw
        s.at_stop = hit_stop                       # any sub-step of this step touched an end stop
        (s.q, s.q_dot, s.theta, s.theta_dot), s.t, s.stuck, s.work, s.impact_loss = y, t, stuck, work, lost
        return s
