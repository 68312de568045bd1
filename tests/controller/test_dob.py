import math

import numpy as np
import pytest

from controller.dob import DisturbanceObserver, VariableBandwidthLPF


@pytest.mark.parametrize("g_m", [2.0, 5.0, 20.0])
def test_dob_converges_to_a_constant_disturbance_with_time_constant_one_over_gm(g_m):
    M, k, dt, T_d = 0.5, 0.206, 1e-4, 0.8
    dob = DisturbanceObserver(g_m, M, k)
    qd, current = 0.0, 1.0
    est = []
    for n in range(int(5 / g_m / dt)):
        est.append(dob.update(current, qd, dt))
        qd += (k * current - T_d) / M * dt       # true plant: M q'' = G K I - T_dis  (eq. 22)
    est = np.array(est)
    t = np.arange(est.size) * dt
    # first-order response: T^(tau) = (1 - 1/e) T_d
    assert np.interp(1.0 / g_m, t, est) == pytest.approx((1 - math.exp(-1)) * T_d, rel=0.02)
    assert est[-1] == pytest.approx(T_d * (1 - math.exp(-5)), rel=0.02)


def test_variable_bandwidth_filter_cutoff_follows_kf_s():
    k_f, dt = 1500.0, 1e-3
    for s in (0.001, 0.004, 0.02):
        f = VariableBandwidthLPF(k_f)
        g_f = k_f * s
        tau = 1.0 / g_f
        ys = [f.step(1.0, s, dt) for _ in range(int(3 * tau / dt))]
        assert f.cutoff == pytest.approx(g_f)
        assert ys[int(round(tau / dt)) - 1] == pytest.approx(1 - math.exp(-1), abs=0.02)


def test_filter_is_stable_when_gf_dt_is_large():
    f = VariableBandwidthLPF(1500.0)
    y = [f.step(u, 2.0, 1e-3) for u in (1.0, -1.0, 1.0, -1.0)]   # g_f dt = 3: forward Euler would blow up
    assert all(abs(v) <= 1.0 for v in y)
