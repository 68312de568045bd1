"""The DBC sensor backend: its fast path against cantools, the frame checks, every misconfiguration."""
import dataclasses
import math
import random
from pathlib import Path

import can
import cantools
import pytest

from controller.errors import ConfigError
from drivers.dbc_sensor import DbcSensor, compile_signal, load_map
from drivers.device import Port
from drivers.device_config import DbcSensorConfig
from drivers.protocol_v1.codec import frame_crc
from hil.config import load_config

ROOT = Path(__file__).resolve().parents[2]
LAB_DBC = ROOT / "examples" / "lab_psd.dbc"
LAB = ROOT / "examples" / "lab.toml"


def lab_cfg(**kw) -> DbcSensorConfig:
    base = dict(file=str(LAB_DBC), message="PSD_CAMERA", angle_signal="SwayAngle", valid_signal="AngleValid",
                counter_signal="Counter", crc_signal="Crc")
    base.update(kw)
    return DbcSensorConfig(**base)


@pytest.mark.parametrize("dbc", [LAB_DBC, ROOT / "drivers" / "crane.dbc"])
def test_compiled_signals_decode_and_encode_as_cantools_does(dbc):
    """Big-endian (lab) and little-endian (crane.dbc) signals, multiplexed or not, on random frames."""
    db = cantools.database.load_file(str(dbc))
    rnd = random.Random(7)
    for msg in db.messages:
        fields = {s.name: compile_signal(s, msg.length, "t") for s in msg.signals}
        for _ in range(500):
            data = bytearray(rnd.randrange(256) for _ in range(msg.length))
            if msg.is_multiplexed():
                data[0] &= 0xF1                    # pages 0 and 1: the ones the DBC defines
            data = bytes(data)
            for name, v in msg.decode(data, decode_choices=False).items():
                assert fields[name].value(data) == pytest.approx(v, abs=1e-12), name
    m = db.messages[0]
    vals = {s.name: (s.minimum if s.minimum is not None else 0) for s in m.signals}
    if m.is_multiplexed():
        vals = {"Page": 0, "Counter": 9, "SwayAngle": -12.345, "AngleValid": 1, "SpotLost": 0, "Crc": 0xA5}
    buf = bytearray(m.length)
    for name, v in vals.items():
        f = compile_signal(m.get_signal_by_name(name), m.length, "t")
        f.put_raw(buf, f.raw_of(v))
    assert bytes(buf) == m.encode(vals, strict=False)


def frame(deg: float, counter: int, valid: int = 1, page: int = 0, crc_ok: bool = True) -> can.Message:
    db = cantools.database.load_file(str(LAB_DBC))
    m = db.get_message_by_name("PSD_CAMERA")
    if page:
        data = bytearray(m.encode({"Page": 1, "LightIntensity": 100, "SensorTemp": 20.0}))
    else:
        data = bytearray(m.encode({"Page": 0, "Counter": counter, "SwayAngle": deg, "AngleValid": valid,
                                   "SpotLost": 0, "Crc": 0}))
        data[7] = frame_crc(m.frame_id, bytes(data[:7])) ^ (0 if crc_ok else 0x5A)
    return can.Message(arbitration_id=m.frame_id, data=bytes(data), is_extended_id=False)


def sensor() -> DbcSensor:
    exp = load_config(LAB)
    return DbcSensor(exp, Port(can.Bus(interface="virtual", channel="dbc-unit")))


def test_frames_are_decoded_checked_and_counted_by_reason():
    s = sensor()
    s.handle(frame(1.5, 0), 0.0)
    assert s._sway.value == pytest.approx(math.radians(1.5)) and s._sway.valid and s._sway.seq == 0
    s.handle(frame(-2.0, 1, valid=0), 0.001)
    assert not s._sway.valid and s._sway.value == pytest.approx(math.radians(-2.0))
    s.handle(frame(0.0, 0, page=1), 0.002)                 # diagnostics page: skipped, not an error
    s.handle(frame(3.0, 2, crc_ok=False), 0.003)           # bad CRC
    short = frame(0.0, 2)
    s.handle(can.Message(arbitration_id=short.arbitration_id, data=short.data[:6], is_extended_id=False), 0.004)
    s.handle(frame(0.1, 5), 0.005)                          # counters 2-4 lost
    st = s.stats()
    assert st["frames_accepted"] == 3 and st["frames_lost"] == 3 and st["other_mux_pages"] == 1
    assert st["frames_rejected"]["bad_crc"] == 1 and st["frames_rejected"]["wrong_length"] == 1
    assert s._sway.seq == 5                                # counter 1 -> 5: plausibility sees 4 periods pass
    s.handle(frame(0.1, 5), 0.006)                          # the same counter again: a replay
    from drivers.device import Reading
    r = Reading()
    s.update(r, frozenset({"sway_sensor"}), 0.006)
    assert s.stats()["frames_rejected"]["stale_counter"] == 1 and "out of sequence" in r.alarm


def test_quantisation_model_is_the_round_trip():
    m = load_map(lab_cfg(), 20.0)
    for theta in (0.0, 1e-4, -0.0123456, math.radians(19.99)):
        buf = bytearray(8)
        m.angle.put_raw(buf, m.angle.raw_of(math.degrees(theta)))
        assert m.quantise(theta) == m.sway_of(bytes(buf))
        assert abs(m.quantise(theta) - theta) <= math.radians(0.0005) + 1e-15


@pytest.mark.parametrize("kw, field", [
    (dict(file="/nonexistent/lab.dbc"), "device.dbc.file"),
    (dict(message="NO_SUCH"), "device.dbc.message = 'NO_SUCH'"),
    (dict(angle_signal="Nope"), "device.dbc.angle_signal = 'Nope'"),
    (dict(valid_signal="LightIntensity"), "device.dbc.valid_signal = 'LightIntensity': on another multiplexer page"),
    (dict(crc_signal="SwayAngle"), "device.dbc.crc_signal"),
    (dict(counter_signal="SwayAngle"), "device.dbc.counter_signal"),
    (dict(unit="rad"), "cannot hold"),         # 0.001 rad per bit: +-32.8 rad holds; but ...
    (dict(unit="mrad"), "device.dbc.unit = 'mrad', but lab_psd.dbc gives signal SwayAngle the unit 'deg'"),
])
def test_misconfiguration_names_the_field(kw, field, tmp_path):
    if kw.get("unit") == "rad":        # ... a signal read in urad holds only +-32767 urad = +-1.9 deg < 20 deg
        dbc = tmp_path / "lab_psd.dbc"   # (a DBC that gives no unit: the range check is what catches it)
        dbc.write_text((Path(LAB).parent / "lab_psd.dbc").read_text().replace('"deg" HIL', '"" HIL'))
        kw = dict(unit="urad", file=str(dbc))
    with pytest.raises(ConfigError, match=field.replace("(", r"\(")):
        load_map(lab_cfg(**kw), 20.0)


def test_crc_needs_a_counter_and_a_dbc_sensor_needs_its_signals():
    with pytest.raises(ConfigError, match="crc_signal.*needs counter_signal"):
        DbcSensorConfig(crc_signal="Crc")
    from drivers.device_config import DeviceConfig
    with pytest.raises(ConfigError, match="device.dbc.file"):
        DeviceConfig(sway_sensor="dbc")


def test_lab_toml_resolves_the_dbc_next_to_it():
    exp = load_config(LAB)
    assert Path(exp.device.dbc.file) == LAB_DBC


def test_a_counter_jump_beyond_half_its_range_is_out_of_sequence_and_raises_the_alarm():
    from drivers.device import Reading
    s = sensor()                                            # a 4-bit counter: gaps up to 8 are lost frames
    s.handle(frame(0.5, 0), 0.0)
    s.handle(frame(0.5, 9), 0.001)                          # 9 steps on: not a loss, a different sequence
    assert s.stats()["frames_rejected"]["out_of_sequence"] == 1 and s._sway.seq == 0
    r = Reading()
    s.update(r, frozenset({"sway_sensor"}), 0.001)
    assert "out of sequence" in r.alarm and "counter 9 after 0" in r.alarm
    s.handle(frame(0.5, 8), 0.002)                          # 8 steps from 0: 7 frames lost, accepted
    assert s.stats()["frames_lost"] == 7 and s._sway.seq == 8


def test_the_sensors_offset_is_subtracted():
    exp = load_config(LAB)
    exp = dataclasses.replace(exp, device=dataclasses.replace(exp.device, dbc=dataclasses.replace(
        exp.device.dbc, offset=0.25)))
    s = DbcSensor(exp, Port(can.Bus(interface="virtual", channel="dbc-unit-offset")))
    s.handle(frame(1.5, 0), 0.0)                            # reads 1.5 deg where rest is 0.25 deg
    assert s._sway.value == pytest.approx(math.radians(1.25))
