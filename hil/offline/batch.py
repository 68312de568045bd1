"""The offline simulator for many scenarios at once: numpy arrays across scenarios, one control case.

The same sequence per period as hil/offline/simulate.py (camera -> measurement -> controller ->
whole-mA current -> plant), the same operations in the same order on float64 arrays, so each
scenario's run equals `run_offline` of its configuration to rounding (tests/hil/offline/test_batch.py
proves it to 1e-9 on every case). What varies across scenarios is the rig's true parameters,
disturbances, encoder resolution and the camera's latency and noise; the controller, its gains, the
trajectory and the rates are shared (they are what a sweep evaluates).

Supported (else ConfigError): protocol v1 measurements, both friction models (a stick-slip
sub-step with a stop or a breakaway in it is handed to that scenario's scalar CranePlant, which
locates the event), wind none / step / gust, the camera at the control rate. The scalar code in
controller/ and virtual_rig/ stays the reference (and what the real-time loop runs); this is its
vectorised twin.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from controller.config import ControllerConfig
from controller.errors import ConfigError
from controller.trajectory import Trajectory
from drivers.device import rad_per_count
from hil.offline.effects import draws, split
from virtual_rig.plant import CranePlant


# math's exp and tanh element by element: numpy's own differ from them in the last bit, and a bit
# can flip an encoder count or a micro-radian; sin, cos and sqrt agree exactly (checked by the tests)
_exp_u = np.frompyfunc(math.exp, 1, 1)
_tanh_u = np.frompyfunc(math.tanh, 1, 1)


def _exp(x: np.ndarray) -> np.ndarray:
    return _exp_u(x).astype(float)


def _tanh(x: np.ndarray) -> np.ndarray:
    return _tanh_u(x).astype(float)


@dataclass
class BatchResult:
    time: np.ndarray                 # (n_steps + 1,) [s]
    position_error: np.ndarray       # (n_steps + 1, n_scenarios) [m]
    sway_angle: np.ndarray           # measured [rad]
    current_cmd: np.ndarray          # [A]


def _arr(cfgs, get) -> np.ndarray:
    return np.array([float(get(c)) for c in cfgs])


def _check(cfgs) -> None:
    c0 = cfgs[0]
    for c in cfgs:
        if c.device.drive != "protocol_v1" or c.device.sway_sensor != "protocol_v1" or c.device.sync.enabled:
            raise ConfigError("the batch simulator models protocol v1 measurements only ([device] = protocol_v1)")
        if c.disturbances.wind not in ("none", "step", "gust"):
            raise ConfigError("the batch simulator supports wind = none, step or gust (not noise)")
        if c.psd.rate_hz != c.control_rate_hz:
            raise ConfigError("the batch simulator needs psd.rate_hz = control_rate_hz")
        if (c.controller != c0.controller or c.trajectory != c0.trajectory or c.control_rate_hz != c0.control_rate_hz
                or c.rig.physics_dt != c0.rig.physics_dt or (c.rig.l1, c.rig.l2) != (c0.rig.l1, c0.rig.l2)
                or c.rig.gear_ratio != c0.rig.gear_ratio or c.rig.motor_inertia != c0.rig.motor_inertia
                or c.encoder.gear_ratio != c0.encoder.gear_ratio or c.rig.friction_model != c0.rig.friction_model
                or (c.rig.travel_min, c.rig.travel_max) != (c0.rig.travel_min, c0.rig.travel_max)):
            raise ConfigError("a batch shares the controller, trajectory, rates, linkage, gear, motor inertia, "
                              "friction model and end stops")


class _Plant:
    """virtual_rig/plant.py's CranePlant, vectorised across scenarios (without the energy audit)."""

    def __init__(self, cfgs):
        r0 = cfgs[0].rig
        lk = r0.linkage
        self.q_min, self.q_max = lk.crank_angle(r0.travel_min), lk.crank_angle(r0.travel_max)
        n = r0.gear_ratio
        g = _arr(cfgs, lambda c: c.rig.gravity)
        m = _arr(cfgs, lambda c: c.rig.load_mass)
        self.k = (r0.l1, r0.l1 ** 2, r0.l2 ** 2, m, _arr(cfgs, lambda c: c.rig.rope_length), n,
                  _arr(cfgs, lambda c: c.rig.trolley_mass) + m, r0.motor_inertia * n * n,
                  _arr(cfgs, lambda c: c.rig.torque_constant), n * n * _arr(cfgs, lambda c: c.rig.motor_damping),
                  _arr(cfgs, lambda c: c.rig.trolley_damping), _arr(cfgs, lambda c: c.rig.coulomb_friction),
                  _arr(cfgs, lambda c: c.rig.friction_velocity), _arr(cfgs, lambda c: c.rig.sway_damping), m * g)
        self.f_s = _arr(cfgs, lambda c: c.rig.static_friction)
        self.stribeck = np.maximum(0.0, self.f_s - _arr(cfgs, lambda c: c.rig.coulomb_friction))
        self.v_s = _arr(cfgs, lambda c: c.rig.stribeck_velocity)
        self.any_stribeck = bool(np.any(self.stribeck > 0))
        self.stick_slip = r0.friction_model == "stick_slip"
        # the scalar plants that locate a stick-slip event inside a sub-step, scenario by scenario
        self.scalar = [CranePlant(c.rig, c.disturbances) for c in cfgs] if self.stick_slip else []
        d = [c.disturbances for c in cfgs]
        self.t_dis, self.t_dis_start = _arr(d, lambda x: x.actuator_torque), _arr(d, lambda x: x.actuator_torque_start)
        self.wind_kind = np.array([{"none": 0, "step": 1, "gust": 2}[x.wind] for x in d])
        self.w_force, self.w_start = _arr(d, lambda x: x.wind_force), _arr(d, lambda x: x.wind_start)
        self.w_dur = _arr(d, lambda x: x.wind_duration)
        self.physics_dt = r0.physics_dt
        ns = len(cfgs)
        self.q = np.array([c.rig.linkage.crank_angle(c.rig.initial_position) for c in cfgs])
        self.qd = np.zeros(ns)
        self.th = _arr(cfgs, lambda c: c.rig.initial_sway)
        self.thd = np.zeros(ns)
        self.stuck = np.ones(ns, dtype=bool)
        self.t = 0.0

    def _wind(self, t: float) -> np.ndarray:
        u = (t - self.w_start) / self.w_dur
        gust = np.where(u < 1.0, 0.5 * self.w_force * (1.0 - np.cos(2.0 * math.pi * u)), 0.0)
        w = np.where(self.wind_kind == 1, self.w_force, np.where(self.wind_kind == 2, gust, 0.0))
        return np.where((self.wind_kind == 0) | (t < self.w_start), 0.0, w)

    def _accel(self, q, qd, th, thd, current, t_dis, f_wind, sgn):
        l1, l1sq, l2sq, m, l, N, mt, jeq, kt, nnd, dvx, fc, veps, csw, mg = self.k
        c, s = np.cos(q), np.sin(q)
        r2 = l2sq - l1sq * c * c
        r = np.sqrt(r2)
        J = l1 * c + l1sq * s * c / r                                      # eq. 13 (corrected)
        Jq = -l1 * s + l1sq * ((c * c - s * s) / r - l1sq * s * s * c * c / (r2 * r))
        cth, sth = np.cos(th), np.sin(th)
        xd = J * qd
        if self.stick_slip:
            v = xd / self.v_s
            f_trolley = -dvx * xd - sgn * (fc + (self.f_s - fc) * _exp(-v * v))   # Stribeck
        else:
            if self.any_stribeck:
                v = xd / self.v_s
                fc = fc + self.stribeck * _exp(-v * v)
            f_trolley = -dvx * xd - fc * _tanh(xd / veps)
        q_force = N * (kt * current - t_dis) - nnd * qd + J * (f_trolley + f_wind)
        m11 = jeq + mt * J * J
        m12 = m * l * cth * J
        m22 = m * l * l
        rhs1 = q_force - mt * J * Jq * qd * qd + m * l * sth * J * thd * thd
        rhs2 = l * cth * f_wind - csw * thd - m * l * cth * Jq * qd * qd - mg * l * sth
        det = m11 * m22 - m12 * m12
        return (rhs1 * m22 - m12 * rhs2) / det, (m11 * rhs2 - m12 * rhs1) / det

    def _accel_braked(self, q, qd, th, thd, current, t_dis, f_wind, sgn):
        m, l, csw, mg = self.k[3], self.k[4], self.k[13], self.k[14]
        return np.zeros_like(q), (l * np.cos(th) * f_wind - csw * thd - mg * l * np.sin(th)) / (m * l * l)

    def _hold(self, q, th, thd, current, t_dis, f_wind):
        l1, l1sq, l2sq, m, l, N, mt, jeq, kt, nnd, dvx, fc, veps, csw, mg = self.k
        c, s = np.cos(q), np.sin(q)
        J = l1 * c + l1sq * s * c / np.sqrt(l2sq - l1sq * c * c)
        cth, sth = np.cos(th), np.sin(th)
        rhs1 = N * (kt * current - t_dis) + J * f_wind + m * l * sth * J * thd * thd
        thdd = (l * cth * f_wind - csw * thd - mg * l * sth) / (m * l * l)
        return (m * l * cth * J * thdd - rhs1) / J

    def _rk4(self, acc, q, qd, th, thd, h, current, td, fw, sgn):
        h2 = 0.5 * h
        a1, b1 = acc(q, qd, th, thd, current, td, fw, sgn)
        q2, qd2, th2, thd2 = q + h2 * qd, qd + h2 * a1, th + h2 * thd, thd + h2 * b1
        a2, b2 = acc(q2, qd2, th2, thd2, current, td, fw, sgn)
        q3, qd3, th3, thd3 = q + h2 * qd2, qd + h2 * a2, th + h2 * thd2, thd + h2 * b2
        a3, b3 = acc(q3, qd3, th3, thd3, current, td, fw, sgn)
        a4, b4 = acc(q + h * qd3, qd + h * a3, th + h * thd3, thd + h * b3, current, td, fw, sgn)
        return (q + h * (qd + h * (a1 + a2 + a3) / 6.0), qd + h * (a1 + 2.0 * a2 + 2.0 * a3 + a4) / 6.0,
                th + h * (thd + h * (b1 + b2 + b3) / 6.0), thd + h * (b1 + 2.0 * b2 + 2.0 * b3 + b4) / 6.0)

    def _rail(self, q, qd, th, thd, h, current, td, fw):
        """One stick-slip sub-step: stuck scenarios that stay stuck and slipping ones that keep moving
        the same way are integrated here; the rest (an event inside the sub-step) by their scalar plant."""
        stuck, f_s = self.stuck, self.f_s
        yb = self._rk4(self._accel_braked, q, qd, th, thd, h, current, td, fw, 0.0)
        hold_now = self._hold(q, th, thd, current, td, fw)
        sgn = np.where(qd != 0.0, np.where(qd > 0, 1.0, -1.0), np.where(hold_now > 0, -1.0, 1.0))
        yf = self._rk4(self._accel, q, qd, th, thd, h, current, td, fw, sgn)
        held = stuck & (np.abs(self._hold(yb[0], yb[2], yb[3], current, td, fw)) <= f_s)
        moving = ~stuck & (yf[1] * sgn > 0.0)
        out = [np.where(stuck, b, f) for b, f in zip(yb, yf)]
        for i in np.flatnonzero(~(held | moving)):
            y, self.stuck[i], _, _ = self.scalar[i]._rail_substep(
                (float(q[i]), float(qd[i]), float(th[i]), float(thd[i])), h, bool(stuck[i]),
                float(current[i]), float(td[i]), float(fw[i]))
            for arr, v in zip(out, y):
                arr[i] = v
        return out

    def _halt(self, q, qd, th, thd, mask):
        """CranePlant._halt where `mask`: the crank stopped, the load's momentum kept."""
        l1, l1sq, l2sq, m, l, N, mt, jeq = self.k[:8]
        c, s = np.cos(q), np.sin(q)
        J = l1 * c + l1sq * s * c / np.sqrt(l2sq - l1sq * c * c)
        m12, m22 = m * l * np.cos(th) * J, m * l * l
        return np.where(mask, 0.0, qd), np.where(mask & (qd != 0.0), thd + m12 / m22 * qd, thd)

    def step(self, current: np.ndarray, dt: float) -> None:
        n = max(1, int(math.ceil(dt / self.physics_dt - 1e-9)))
        h = dt / n
        q, qd, th, thd, t = self.q, self.qd, self.th, self.thd, self.t
        for _ in range(n):
            td = np.where(t >= self.t_dis_start, self.t_dis, 0.0)
            fw = self._wind(t)
            if self.stick_slip:
                q, qd, th, thd = self._rail(q, qd, th, thd, h, current, td, fw)
            else:
                q, qd, th, thd = self._rk4(self._accel, q, qd, th, thd, h, current, td, fw, 0.0)
            t += h
            out = (q < self.q_min) | (q > self.q_max)
            if out.any():                                  # inelastic end stop
                qc = np.minimum(np.maximum(q, self.q_min), self.q_max)
                stop = out & (((qc == self.q_min) & (qd < 0)) | ((qc == self.q_max) & (qd > 0)))
                q = np.where(out, qc, q)
                qd, thd = self._halt(q, qd, th, thd, stop)
        self.q, self.qd, self.th, self.thd, self.t = q, qd, th, thd, t


class _Camera:
    """virtual_rig/sensors.py's PsdCamera at the control rate, vectorised: latency in whole periods."""

    def __init__(self, cfgs, theta0: np.ndarray, n_steps: int, dt: float):
        p = [c.psd for c in cfgs]
        self.res = _arr(p, lambda x: x.resolution)
        self.range = _arr(p, lambda x: x.range_rad)
        self.noise = _arr(p, lambda x: x.noise_std)
        # a capture at j*dt is delivered at the first k with j*dt + latency <= k*dt + 1e-9
        self.delay = np.array([max(0, math.ceil((x.latency_s - 1e-9) / dt - 1e-9)) for x in p], dtype=int)
        self.z = np.zeros((n_steps + 1, len(cfgs)))       # each scenario's camera noise, drawn as PsdCamera does
        for i, x in enumerate(p):
            if x.noise_std > 0:
                self.z[:, i] = np.random.default_rng(x.seed).standard_normal(n_steps + 1)
        self.captured = np.zeros((n_steps + 1, len(cfgs)))
        self.primed = self._quantise(theta0)

    def _quantise(self, a: np.ndarray) -> np.ndarray:
        out = np.abs(a) > self.range
        urad = np.round(np.floor(a / self.res + 0.5) * self.res * 1e6)
        return np.where(out, 0.0, urad)

    def update(self, k: int, theta: np.ndarray) -> np.ndarray:
        """The angle [urad] the controller sees at step k."""
        a = theta + np.where(self.noise > 0, self.z[k] * self.noise, 0.0)
        self.captured[k] = self._quantise(a)
        j = k - self.delay
        cols = np.arange(len(j))
        return np.where(j >= 0, self.captured[np.maximum(j, 0), cols], self.primed)


class _Controller:
    """controller/ (base estimator, SMC family, DOB, LPF, super-twisting, adaptive DOB, PD), vectorised."""

    def __init__(self, case: int, cfg: ControllerConfig, ns: int):
        self.case, self.cfg = case, cfg
        n = cfg.nominal
        self.l1, self.l2 = n.l1, n.l2
        self.eta = cfg.smc.eta_x * (2.0 if case == 2 else 1.0)
        self.dob = case in (4, 5, 6, 7)
        self.lpf = case in (5, 7)
        self.inertia = np.full(ns, n.inertia)
        self.first = True
        self.x_prev = self.q_prev = self.th_prev = None
        self.last_current = np.zeros(ns)
        self.integral = np.zeros(ns)
        self.y = np.zeros(ns)                 # LPF state (eq. 33)
        self.z = None                         # DOB low-pass state
        self.u_prev = np.zeros(ns)
        self.v = np.zeros(ns)                 # super-twisting integral
        self.t_slow = np.zeros(ns)            # adaptive DOB: slow part of T^
        self.phi_slow = np.zeros(ns)          # and of its regressor
        self.rate_lp, self.rate_prev = None, np.zeros(ns)
        self.a_dob = None

    def step(self, q: np.ndarray, th: np.ndarray, ref, dt: float):
        cfg, n = self.cfg, self.cfg.nominal
        c, s_ = np.cos(q), np.sin(q)
        r = np.sqrt(self.l2 * self.l2 - self.l1 * self.l1 * c * c)
        x, jac = r + self.l1 * s_, self.l1 * c + self.l1 * self.l1 * s_ * c / r
        if self.first:
            self.first = False
            self.x_prev, self.q_prev, self.th_prev = x, q, th
        xd = (x - self.x_prev) / dt
        qd = (q - self.q_prev) / dt
        self.x_prev, self.q_prev, self.th_prev = x, q, th
        e = x - ref.position
        ed = xd - ref.velocity
        eth = th - ref.sway
        t_hat = 0.0
        if self.case == 3:
            g = cfg.pd
            v_as = g.k_theta * (np.sin(th) - math.sin(ref.sway))
            acc = ref.acceleration - g.k_p * e - g.k_d * (ed - v_as)
        else:
            g = cfg.smc
            self.integral = self.integral + e * dt
            s = g.c_x * e + ed + g.k_i * self.integral - g.c_theta * eth            # (23)
            if self.case == 6:
                st = cfg.sta
                sgn = np.sign(s)
                acc = ref.acceleration - st.k1 * np.sqrt(np.abs(s)) * sgn + self.v - g.k_x * s
            else:
                acc = ref.acceleration - self.eta * s / (np.abs(s) + g.delta) - g.k_x * s  # (27), (28)
                if self.lpf:
                    self.y = self.y + (1.0 - _exp(-(g.k_f * np.abs(s)) * dt)) * (acc - self.y)   # (33)
                    acc = self.y
            if self.dob:                                                             # (32)
                gm_M_qd = g.g_m * self.inertia * qd
                if self.z is None:
                    self.z = gm_M_qd
                else:
                    if self.a_dob is None:
                        self.a_dob = math.exp(-g.g_m * dt)
                    self.z = self.a_dob * self.z + (1.0 - self.a_dob) * self.u_prev
                self.u_prev = n.torque_per_amp * self.last_current + gm_M_qd
                t_hat = self.z - gm_M_qd
        i = (self.inertia * acc / jac + t_hat) / n.torque_per_amp                  # (16)-(22)
        lim = cfg.current_limit
        sat = (i > lim) | (i < -lim)
        i = np.where(i > lim, lim, np.where(i < -lim, -lim, i))
        if self.case == 6:                     # conditional integration (controller/super_twisting.py)
            self.v = np.where(sat & (-sgn * i > 0.0), self.v, self.v - cfg.sta.k2 * sgn * dt)
        if self.case == 7:                     # controller/adaptive_dob.py, the same operations
            ga, m0, gm = cfg.adob, n.inertia, cfg.smc.g_m
            a_slow = 1.0 - math.exp(-2.0 * math.pi * ga.slow_cutoff_hz * dt)
            a_dob = math.exp(-gm * dt)
            if self.rate_lp is None:
                self.rate_lp = qd
            else:
                self.rate_lp = a_dob * self.rate_lp + (1.0 - a_dob) * self.rate_prev
            self.rate_prev = qd
            phi = gm * (qd - self.rate_lp)
            self.t_slow = self.t_slow + a_slow * (t_hat - self.t_slow)
            self.phi_slow = self.phi_slow + a_slow * (phi - self.phi_slow)
            rr, phi_f = t_hat - self.t_slow, phi - self.phi_slow
            m = self.inertia + dt * (ga.gamma * rr * phi_f - ga.sigma * (self.inertia - m0))
            self.inertia = np.minimum(np.maximum(m, ga.min_ratio * m0), ga.max_ratio * m0)
        self.last_current = i
        return e, i


def run_batch(cfgs: list, case: int, progress=None) -> BatchResult:
    """Each configuration's run of `case`, together; `progress(k, n)` now and then."""
    if not cfgs:
        raise ConfigError("a batch needs at least one scenario")
    _check(cfgs)
    c0 = cfgs[0]
    dt, n = c0.dt, c0.n_steps
    ns = len(cfgs)
    plant = _Plant(cfgs)
    cam = _Camera(cfgs, plant.th, n, dt)
    ctrl = _Controller(case, c0.controller, ns)
    traj = Trajectory(c0.trajectory, c0.controller.nominal)
    rpc = np.array([rad_per_count(c.encoder.counts_per_rev, c.encoder.gear_ratio) for c in cfgs])
    E, TH, I = (np.empty((n + 1, ns)) for _ in range(3))
    effects = [c.loop_effects for c in cfgs]
    active = [e.active for e in effects]
    if any(active) and not all(active) or len({e.late_fraction for e in effects}) > 1:
        raise ConfigError("a batch's scenarios either all have [loop_effects] or none, with one late_fraction")
    if active[0]:
        d = [draws(e, n + 1) for e in effects]
        stale = np.stack([s for s, _ in d], axis=1)
        late = np.stack([la for _, la in d], axis=1)
        first, second = split(effects[0], dt)
    q_prev = th_prev = None
    i_prev = np.zeros(ns)
    for k in range(n + 1):
        t = k * dt
        th_m = cam.update(k, plant.th) * 1e-6
        q_m = np.floor(plant.q / rpc + 0.5) * rpc                    # whole counts (ENCODER bytes 0-3)
        if active[0]:                                                # a stale sample: the previous period's
            use = stale[k] & (q_prev is not None)
            q_now, th_now = q_m, th_m
            if q_prev is not None:
                q_m, th_m = np.where(use, q_prev, q_m), np.where(use, th_prev, th_m)
            q_prev, th_prev = q_now, th_now
        e, i = ctrl.step(q_m, th_m, traj.sample(t), dt)
        E[k], TH[k], I[k] = e, th_m, i
        if k < n:
            mA = np.round(i * 1000.0)                                # whole mA (DRIVE_CMD bytes 0-1)
            cur = np.clip(mA, -32768, 32767) * 0.001
            if active[0]:
                plant.step(np.where(late[k], i_prev, cur), first)
                plant.step(cur, second)
            else:
                plant.step(cur, dt)
            i_prev = cur
        if progress is not None and k % 500 == 0:
            progress(k, n)
    return BatchResult(np.arange(n + 1) * dt, E, TH, I)
