
import can
import pytest

from controller.errors import ConfigError
from drivers.bus import BusConfig, open_bus, resolve, vcan0_present
from tests.helpers import RawLink
from drivers.protocol_v1.codec import Codec, EncoderFrame


def test_default_is_vcan0_or_the_host_local_bus(monkeypatch):
    for k in ("CAN_INTERFACE", "CAN_CHANNEL", "CAN_BITRATE", "CAN_CONFIG"):
        monkeypatch.delenv(k, raising=False)
    monkeypatch.setattr(can, "rc", {})
    monkeypatch.setattr(can.util, "CONFIG_FILES", [])
    kw = resolve(BusConfig())
    if vcan0_present():
        assert kw == {"interface": "socketcan", "channel": "vcan0"}
    else:
        assert kw == {"interface": "crane_local", "channel": "crane"}


def test_environment_is_honoured_like_python_can(monkeypatch):
    monkeypatch.setattr(can, "rc", {})
    monkeypatch.setenv("CAN_INTERFACE", "virtual")
    monkeypatch.setenv("CAN_CHANNEL", "bench7")
    assert resolve(BusConfig())["channel"] == "bench7"
    assert resolve(BusConfig(channel="other"))["channel"] == "other"     # command line wins


def test_udp_multicast_never_leaves_the_host_by_default():
    assert resolve(BusConfig("udp_multicast"))["hop_limit"] == 0
    assert resolve(BusConfig("udp_multicast", options={"hop_limit": 1}))["hop_limit"] == 1


def test_unknown_interface_names_it():
    with pytest.raises(ConfigError, match="nosuchbus"):
        resolve(BusConfig("nosuchbus"))


def test_codec_over_a_real_bus(test_bus, bus_args):
    other = open_bus(bus_args[1])
    try:
        link = RawLink(other)
        codec = Codec()
        for k in range(20):
            cid, data = codec.encode_encoder(1000 + k, 1, k)
            test_bus.send(can.Message(arbitration_id=cid, data=data, is_extended_id=False))
        got = []
        while len(got) < 20:
            msg = other.recv(5.0)
            assert msg is not None, "frames did not arrive"
            f = link.handle(msg, 0.0)
            if isinstance(f, EncoderFrame):
                got.append(f.position_counts)
        assert got == list(range(1000, 1020))
        assert link.codec.stats.lost == 0 and link.codec.stats.rejected_total == 0
        assert link.encoder.last.position_counts == 1019
    finally:
        other.shutdown()
