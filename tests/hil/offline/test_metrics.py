"""Table II metrics on synthetic signals whose answers are worked out by hand (not by the code)."""
import math

import numpy as np
import pytest

from controller.errors import ConfigError
from hil.config import load_config
from hil.offline.metrics import MetricsConfig, compute_metrics

DT = 1e-3
T = np.round(np.arange(0, 15 + DT / 2, DT), 9)      # the paper's 15 s run at 1 kHz
T0, T_TRAVEL = 0.5, 5.4
ZERO = np.zeros_like(T)


def metrics(e=ZERO, th_deg=ZERO, i=ZERO, t=T, **kw):
    return compute_metrics(t, e, np.radians(th_deg), i, T0, T_TRAVEL, **kw)


def test_overshoot_is_the_signed_peak_of_the_travelling_phase_only():
    e = np.where((T > 2.9) & (T < 3.1), -0.02, 0.001)     # -20 mm while travelling ...
    e = np.where(T > 7.0, 0.05, e)                        # ... +50 mm after arrival: not an overshoot
    e = np.where(T < 0.4, 0.3, e)                         # before t0: not part of the move
    assert metrics(e).max_overshoot == -0.02


def test_steady_state_error_is_the_mean_over_the_last_second():
    e = np.where(T >= 14.0 + 1e-9, 0.001, 0.01)           # 10 mm until 14 s, then 1 mm
    e = np.where((T > 14.5) & (T <= 15.0), 0.003, e)      # and 3 mm in the last half second
    # mean over (14, 15]: half at 1 mm, half at 3 mm
    assert metrics(e).steady_state_error == pytest.approx(0.002, abs=2e-6)


def test_sway_peak_to_peak_is_read_in_the_papers_window_10_to_15_s():
    th = np.where(T < 10.0, 3.0 * np.sin(2 * np.pi * 0.6 * T), 0.25 * np.sin(2 * np.pi * 0.6 * T))
    m = metrics(th_deg=th)
    assert m.arrival_window == (10.0, 15.0) and not m.notes
    # 3 full periods of 0.6 Hz in the window: both extremes reached
    assert m.sway_peak_to_peak == pytest.approx(0.5, abs=1e-4)


def test_total_variation_of_a_square_wave():
    i = np.where(T >= T0, np.where((np.round(T / DT).astype(int) % 2) == 0, 1.0, -1.0), 0.0)
    n = np.count_nonzero(T >= T0)
    # every step after t0 is 2 A; the span is 14.5 s
    assert metrics(i=i).current_total_variation == pytest.approx(2.0 * (n - 1) / 14.5, rel=1e-9)


def residual_gain(f_hz, fc_hz=20.0, dt=DT):
    """|1 - H(e^jwT)| of y[n] = y[n-1] + a (v[n] - y[n-1]), a = 1 - exp(-2 pi fc T), worked out by hand:
    1 - H = (1 - a)(1 - z^-1) / (1 - (1 - a) z^-1). About f/fc below the cut-off, ~1 above."""
    a = 1 - math.exp(-2 * math.pi * fc_hz * dt)
    w = 2 * math.pi * f_hz * dt
    return (1 - a) * 2 * math.sin(w / 2) / math.sqrt(1 + (1 - a) ** 2 - 2 * (1 - a) * math.cos(w))


def test_chattering_is_the_content_above_the_20_hz_cut_off():
    a = 4.0
    for f, gain in ((20.0, 0.664), (200.0, 0.934), (1.0, 0.0469)):      # 1/sqrt2, ~1 and ~f/fc, discretised
        assert residual_gain(f) == pytest.approx(gain, abs=1e-3)
        hf = metrics(i=a * np.sin(2 * np.pi * f * T)).current_hf_rms
        assert hf == pytest.approx(a / math.sqrt(2) * gain, rel=0.01), f


def test_settling_time_is_the_last_exit_from_the_band_after_arrival():
    th = np.where(T < 8.25, 0.2, 0.01)
    th = np.where((T > 1.0) & (T < 2.0), 5.0, th)
    assert metrics(th_deg=th).sway_settling_time == pytest.approx(8.25 - DT, abs=1e-9)
    assert math.isnan(metrics(th_deg=np.full_like(T, 0.01)).sway_settling_time)   # never left the band


def test_a_settling_exit_below_the_band_counts_as_much_as_one_above_it():
    th = np.where(T < 9.5, -0.2, 0.01)              # after arrival the last exit is on the negative side
    assert metrics(th_deg=th).sway_settling_time == pytest.approx(9.5 - DT, abs=1e-9)


def test_a_constant_current_has_no_chattering():
    """20 A held from the start: nothing above the cut-off, so current_hf_rms is 0 (a low-pass that
    started from 0 A would count its own 20 A step response as chattering)."""
    assert metrics(i=np.full_like(T, 20.0)).current_hf_rms == pytest.approx(0.0, abs=1e-9)


def test_saturation_share_counts_cycles_at_the_limit():
    i = np.where((T >= 5.0) & (T < 8.0), -30.0, 10.0)
    n = np.count_nonzero(T >= T0)
    assert metrics(i=i, current_limit=30.0).saturation_share == pytest.approx(3000 / n, abs=1.5 / n)


def test_a_shorter_run_gets_a_derived_window_and_a_note_not_a_nan():
    t = T[T <= 8.0 + 1e-9]
    th = np.where(t > 6.0, 0.1 * np.sin(2 * np.pi * 1.0 * t), 2.0)
    m = metrics(e=np.zeros_like(t), th_deg=th, i=np.zeros_like(t), t=t)
    assert m.arrival_window == (T_TRAVEL, 8.0)
    assert m.sway_peak_to_peak == pytest.approx(2.0 + 0.1, abs=1e-3)   # 2 deg until 6 s, then a -0.1 dip
    assert any("arrival window is [5.4, 8]" in n for n in m.notes)


def test_a_run_that_ends_on_arrival_says_why_its_sway_figure_is_nan():
    t = T[T <= T_TRAVEL + 1e-9]
    m = metrics(e=np.zeros_like(t), th_deg=np.zeros_like(t), i=np.zeros_like(t), t=t)
    assert math.isnan(m.sway_peak_to_peak)
    assert any(n.startswith("sway_peak_to_peak: fewer than 2 samples") for n in m.notes)


def test_windows_are_configurable_and_validated(tmp_path):
    th = np.where(T < 12.0, 1.0, 0.0)
    assert metrics(th_deg=th, cfg=MetricsConfig(arrival_window_s=2.0)).sway_peak_to_peak == 0.0
    assert metrics(th_deg=th).sway_peak_to_peak == 1.0
    p = tmp_path / "m.toml"
    p.write_text("[metrics]\narrival_window_s = -1.0\n")
    with pytest.raises(ConfigError, match="metrics.arrival_window_s"):
        load_config(p)
