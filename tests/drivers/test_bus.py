
import can
import pytest

from controller.errors import ConfigError
from drivers.bus import BusConfig, BusError, open_bus, resolve, vcan0_present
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


@pytest.mark.vcan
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


def hil_parser(command: str):
    from hil.cli import build_parser
    return build_parser(), command


@pytest.mark.parametrize("command", ["rig", "control", "demo", "bench", "scan"])
def test_every_bus_flag_python_cans_own_tools_take_works_on_hil(command):
    import argparse
    import can.cli
    ref = argparse.ArgumentParser()
    can.cli.add_bus_arguments(ref, filter_arg=True)       # what can.logger / can.player / can.viewer add
    theirs = {s for a in ref._actions for s in a.option_strings if s not in ("-h", "--help")}
    from hil.cli import build_parser
    sub = next(a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction)).choices[command]
    ours = {s for a in sub._actions for s in a.option_strings}
    assert theirs <= ours, theirs - ours


def test_a_can_logger_command_line_means_the_same_bus_here_and_round_trips_to_a_child():
    from hil.cli import build_parser
    from drivers.bus import bus_argv, bus_config_from_args
    argv = ["control", "-i", "virtual", "-c", "bench7", "-b", "500000", "--fd", "--data-bitrate", "2000000",
            "--filter", "100:7FC", "200~7F0", "--bus-kwargs", "receive_own_messages=True", "preserve_timestamps=1"]
    args = build_parser().parse_args(argv)
    cfg = bus_config_from_args(args)
    assert (cfg.interface, cfg.channel, cfg.bitrate) == ("virtual", "bench7", 500000)
    assert cfg.options["fd"] is True and cfg.options["data_bitrate"] == 2_000_000
    assert cfg.options["can_filters"][0] == {"can_id": 0x100, "can_mask": 0x7FC} and len(cfg.options["can_filters"]) == 2
    assert cfg.options["receive_own_messages"] is True and cfg.options["preserve_timestamps"] == 1
    kw = resolve(cfg)
    again = resolve(bus_config_from_args(build_parser().parse_args(["control", *bus_argv(kw)])))
    assert again == kw                                          # a child process opens exactly this bus
    bus = can.Bus(**kw)                                         # and python-can opens it
    bus.shutdown()
    with pytest.raises(BusError, match="in-process bus"):       # where no other process can hear it
        open_bus(cfg)


def test_the_old_bus_opt_spelling_still_works_with_a_deprecation_warning():
    from hil.cli import build_parser
    from drivers.bus import bus_config_from_args
    warned = []
    cfg = bus_config_from_args(build_parser().parse_args(["rig", "--bus-opt", "port=43200"]), warn=warned.append)
    assert cfg.options["port"] == 43200 and "--bus-kwargs" in warned[0]


def test_a_udp_multicast_reader_held_up_for_a_while_loses_no_frame(udp_bus_args):
    """4000 frames (4 s at 1 kHz) sent while the reader is not reading: all there when it reads.
    python-can's default socket buffer held about 200 of them (a lockstep run beside a junk flood
    then lost an answer and stopped)."""
    rx, tx = open_bus(udp_bus_args[1], warn=lambda t: None), open_bus(udp_bus_args[1], warn=lambda t: None)
    try:
        for k in range(4000):
            tx.send(can.Message(arbitration_id=0x100, data=k.to_bytes(2, "little"), is_extended_id=False))
        got = []
        while (m := rx.recv(0.5)) is not None:
            got.append(int.from_bytes(m.data, "little"))
        assert got == list(range(4000)), f"{len(got)} of 4000 frames read"
    finally:
        rx.shutdown()
        tx.shutdown()
