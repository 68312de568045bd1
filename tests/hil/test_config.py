import pytest

from controller.errors import ConfigError
from hil.config import ExperimentConfig, load_config, to_toml


def write(tmp_path, text):
    p = tmp_path / "cfg.toml"
    p.write_text(text)
    return p


def test_defaults_are_table_i_and_the_paper_scenario():
    cfg = load_config()
    assert cfg.scenario == "paper"
    n, g = cfg.controller.nominal, cfg.controller.smc
    assert (n.trolley_mass, n.load_mass, n.rope_length, n.inertia, n.torque_constant) == (3.0, 1.0, 0.64, 0.5, 10.3)
    assert (g.c_x, g.c_theta, g.k_i, g.k_x, g.eta_x, g.delta, g.g_m, g.k_f) == (3.0, 3.54, 0.05, 5.45, 5.45, 0.0004, 5.0, 1500.0)
    assert cfg.rig.trolley_mass == 3.5 and cfg.disturbances.actuator_torque == 0.85


def test_toml_round_trip(tmp_path):
    cfg = load_config(write(tmp_path, "[controller.smc]\neta_x = 7.0\n[rig]\nload_mass = 1.2\n"))
    assert cfg.controller.smc.eta_x == 7.0 and cfg.rig.load_mass == 1.2
    again = load_config(write(tmp_path, to_toml(cfg)))
    assert again == cfg


@pytest.mark.parametrize("text, needle", [
    ("[rig]\nload_mass = -1.0\n", "rig: load_mass = -1.0"),
    ("[rig]\nl1 = 0.9\n", "l2"),
    ("[controller.smc]\nbogus = 1\n", "controller.smc.bogus: unknown setting"),
    ("[trajectory]\nv_max = 'fast'\n", "trajectory.v_max = 'fast': expected float"),
    ("scenario = 'moon'\n", "scenario = 'moon'"),
    ("[trajectory]\nv_max = 0.8\n", "end position"),       # 2.46 m: beyond the linkage
    ("[trajectory]\nstart_position = 0.05\n", "initial_position = 0.05"),
    ("control_rate_hz = 5\n", "control_rate_hz"),
    ("[rig\n", "not valid TOML"),
])
def test_bad_config_values_name_the_field(tmp_path, text, needle):
    with pytest.raises(ConfigError, match=None) as err:
        load_config(write(tmp_path, text))
    assert needle in str(err.value)


def test_missing_file(tmp_path):
    with pytest.raises(ConfigError, match="no such file"):
        load_config(tmp_path / "nope.toml")


def test_config_error_is_a_value_error():
    with pytest.raises(ValueError):
        ExperimentConfig(control_rate_hz=-1)


def test_safety_realtime_and_telemetry_settings_are_validated_by_name(tmp_path):
    from controller.errors import ConfigError
    from hil.config import load_config
    bad = {
        "[safety]\nposition_min = 1.0\nposition_max = 0.5\n": "safety.position_min/position_max",
        "[safety]\nsensor_timeout_periods = 0.5\n": "safety.sensor_timeout_periods",
        "[realtime]\nsched_priority = 120\n": "realtime.sched_priority",
        "[telemetry]\nlisten = \"127.0.0.1:7447\"\n": "telemetry.listen",
        "[telemetry]\nrig_name = \"a/b\"\n": "telemetry.rig_name",
        "[telemetry]\nmode = \"server\"\n": "telemetry.mode",
        "[protocol]\nencoder_id = 0x110\n": "protocol ids",
    }
    for text, name in bad.items():
        p = tmp_path / "bad.toml"
        p.write_text(text)
        try:
            load_config(p)
        except ConfigError as exc:
            assert name in str(exc), (text, str(exc))
        else:
            raise AssertionError(f"accepted: {text}")
    # a PSD slower than the timeout allows would stop every run: refused at start-up
    p = tmp_path / "slow.toml"
    p.write_text("[psd]\nrate_hz = 100.0\n")
    try:
        load_config(p)
    except ConfigError as exc:
        assert "slowest sensor" in str(exc)
    else:
        raise AssertionError("accepted a 100 Hz PSD with a 5 ms timeout")


def test_config_show_gives_each_key_its_unit_and_identifiers_in_hex(tmp_path):
    cfg = load_config()
    text = to_toml(cfg)
    lines = text.splitlines()
    assert "drive_cmd_id = 0x110" in lines and "node_id = 1" in lines            # CAN ids hex, node ids decimal
    rope = next(s for s in lines if s.startswith("rope_length = 0.64"))
    assert rope.split("#", 1)[1].strip() == "l [m]"
    cia = lines[lines.index("[device.cia402]"):]
    tc = next(s for s in cia if s.startswith("torque_constant = 0.0412"))
    assert "0x6076" in tc and "K_t * 0x6075" in tc                                # a comment over several lines, whole
    assert load_config(write(tmp_path, text)) == cfg                             # and it still loads as it was
