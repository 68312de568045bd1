import math

import pytest

from controller.errors import ConfigError
from virtual_rig.sensors import EncoderConfig, PsdCamera, PsdConfig, encoder_counts


def test_encoder_quantisation():
    cfg = EncoderConfig()
    assert cfg.rad_per_count == pytest.approx(2 * math.pi / (16384 * 50))
    assert encoder_counts(cfg, 0.0) == 0
    assert encoder_counts(cfg, 2 * math.pi) == 16384 * 50
    assert encoder_counts(cfg, 0.49 * cfg.rad_per_count) == 0
    assert encoder_counts(cfg, -1.51 * cfg.rad_per_count) == -2


def test_psd_rate_and_latency():
    cam = PsdCamera(PsdConfig(rate_hz=100.0, latency_s=0.02))
    got = []
    for k in range(200):                    # 1 kHz caller, angle = time
        t = k * 1e-3
        s = cam.update(t, t * 1e-3)
        if s is not None:
            got.append((t, s))
    assert len(got) == 18                   # one every 10 ms, the first after 20 ms
    t, s = got[0]
    assert t == pytest.approx(0.02) and s.capture_time == 0.0
    t, s = got[5]
    assert t - s.capture_time == pytest.approx(0.02)


def test_psd_quantisation_noise_and_range():
    cam = PsdCamera(PsdConfig(resolution=1e-5))
    assert cam.update(0.0, 0.0001234).angle_urad == 120
    out = PsdCamera(PsdConfig()).update(0.0, 0.5)
    assert out.out_of_range and not out.valid
    noisy = PsdCamera(PsdConfig(noise_std=1e-4, seed=3))
    vals = [noisy.update(k * 1e-3, 0.0).angle_urad for k in range(2000)]
    sd = (sum(v * v for v in vals) / len(vals)) ** 0.5
    assert sd == pytest.approx(100, rel=0.1)


def test_bad_sensor_config():
    with pytest.raises(ConfigError, match="counts_per_rev"):
        EncoderConfig(counts_per_rev=0)
    with pytest.raises(ConfigError, match="latency"):
        PsdConfig(latency_s=-0.1)


def test_a_camera_with_latency_shows_the_load_at_rest_until_its_first_frame_arrives():
    cam = PsdCamera(PsdConfig(rate_hz=1000.0, latency_s=0.003))
    cam.prime(0.01)
    assert cam.latest.angle_urad == 10_000 and cam.latest.valid       # seen before t = 0
    for k in range(3):
        assert cam.update(k * 1e-3, 0.02) is None                    # the first capture is still in flight
    assert cam.latest.angle_urad == 10_000
    assert cam.update(0.003, 0.02).angle_urad == 20_000              # 3 ms later it arrives


def test_offline_and_lockstep_runs_with_camera_latency_do_not_need_a_frame_at_t0():
    from hil.config import load_config
    from hil.offline.simulate import run_offline
    m = run_offline(load_config(None, {"psd": {"latency_s": 0.003}, "trajectory": {"duration": 6.0}}), 5).metrics
    assert abs(m.max_overshoot) < 0.05
