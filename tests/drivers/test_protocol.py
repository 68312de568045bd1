import cantools
import pytest
from hypothesis import given
from hypothesis import strategies as st
from pathlib import Path

from drivers.protocol_v1.codec import (Codec, DriveCmd, EncoderFrame, EncoderStatus, ProtocolConfig, PsdFrame, PsdStatus, Reason,
                              Rejection, RigStatusFrame, crc8, frame_crc)
from controller.errors import ConfigError

DBC = cantools.database.load_file(str(Path(__file__).parents[2] / "drivers" / "crane.dbc"))


def test_crc_check_value():
    assert crc8(b"123456789") == 0x4B
    assert frame_crc(0x0201, b"\x00" * 7) == crc8(b"\x01\x02" + b"\x00" * 7)


@given(st.integers(-32768, 32767), st.integers(0, 7), st.integers(0, 0xFFFF))
def test_drive_cmd_round_trip_and_dbc_agreement(ma, flags, cycle):
    tx, rx = Codec(), Codec()
    can_id, data = tx.encode_drive_cmd(ma / 1000, flags, cycle)
    f = rx.decode(can_id, data)
    assert f == DriveCmd(ma * 0.001, flags, cycle, 0)
    d = DBC.decode_message(can_id, data)
    assert d["current_cmd"] == pytest.approx(ma / 1000, abs=1e-9)
    assert (d["enable"], d["fault_reset"], d["quick_stop"]) == (flags & 1, flags >> 1 & 1, flags >> 2 & 1)
    assert d["cycle"] == cycle and d["counter"] == data[6] and d["crc"] == data[7]


@given(st.integers(-2**31, 2**31 - 1), st.integers(0, 0x1F), st.integers(0, 255))
def test_encoder_round_trip_and_dbc_agreement(counts, status, echo):
    can_id, data = Codec().encode_encoder(counts, status, echo)
    assert Codec().decode(can_id, data) == EncoderFrame(counts, status, echo, 0)
    d = DBC.decode_message(can_id, data)
    assert d["position"] == counts and d["echo"] == echo
    for bit, name in enumerate(("drive_enabled", "fault", "watchdog_tripped", "current_limited", "travel_limit")):
        assert d[name] == status >> bit & 1, name
        assert d[name] == bool(status & EncoderStatus[name.upper()]), name     # the codec's names agree


@given(st.integers(-3_141_593, 3_141_593), st.integers(0, 3))
def test_psd_round_trip_and_dbc_agreement(urad, status):
    can_id, data = Codec().encode_psd(urad, status)
    f = Codec().decode(can_id, data)
    assert f == PsdFrame(urad * 1e-6, status, 0)
    d = DBC.decode_message(can_id, data)
    assert d["sway_angle"] == pytest.approx(urad * 1e-6, abs=1e-12)
    assert d["valid"] == bool(status & PsdStatus.VALID) and d["out_of_range"] == bool(status & PsdStatus.OUT_OF_RANGE)


@given(st.integers(0, 3), st.integers(0, 255), st.integers(-32768, 32767), st.integers(0, 0xFFFF))
def test_rig_status_round_trip_and_dbc_agreement(state, fault, ma, rejected):
    can_id, data = Codec().encode_rig_status(state, fault, ma / 1000, rejected)
    assert Codec().decode(can_id, data) == RigStatusFrame(state, fault, ma * 0.001, rejected, 0)
    d = DBC.decode_message(can_id, data, decode_choices=False)
    assert (d["state"], d["fault_code"], d["rejected_frames"]) == (state, fault, rejected)
    assert d["measured_current"] == pytest.approx(ma / 1000, abs=1e-9)


def test_each_rejection_reason_is_typed_and_counted():
    tx, rx = Codec(), Codec()
    can_id, good = tx.encode_encoder(5, 1, 0)
    assert isinstance(rx.decode(can_id, good[:7]), Rejection)
    bad = bytearray(good)
    bad[0] ^= 1
    r = rx.decode(can_id, bytes(bad))
    assert r.reason == Reason.BAD_CRC
    assert isinstance(rx.decode(can_id, good), EncoderFrame)
    assert rx.decode(can_id, good).reason == Reason.STALE_COUNTER      # same counter again
    _, oor = tx.encode_psd(4_000_000, 1)
    assert rx.decode(0x121, oor).reason == Reason.OUT_OF_RANGE
    assert rx.decode(can_id, good, is_extended=True).reason == Reason.WRONG_FORMAT
    assert rx.decode(0x555, b"\x00" * 8) is None and rx.stats.ignored == 1
    assert rx.stats.rejected == {"wrong_length": 1, "bad_crc": 1, "stale_counter": 1, "out_of_range": 1,
                                 "wrong_format": 1, "out_of_sequence": 0}
    assert rx.stats.accepted == 1


def test_counter_wraps_and_gaps_count_lost_frames():
    tx, rx = Codec(), Codec()
    frames = [tx.encode_drive_cmd(0.0, 0, k) for k in range(600)]
    for k, (cid, data) in enumerate(frames):
        if k % 100 == 7:
            continue                 # lose one in a hundred
        assert isinstance(rx.decode(cid, data), DriveCmd)
    assert frames[256][1][6] == 0     # 255 wrapped to 0
    assert rx.stats.lost == 6 and rx.stats.rejected_total == 0


def test_current_saturates_in_int16():
    cid, data = Codec().encode_drive_cmd(100.0, 1, 0)
    assert Codec().decode(cid, data).current_cmd == pytest.approx(32.767)


def test_ids_are_configurable_and_validated():
    c = Codec(ProtocolConfig(drive_cmd_id=0x200))
    cid, data = c.encode_drive_cmd(1.0, 1, 0)
    assert cid == 0x200 and isinstance(Codec(ProtocolConfig(drive_cmd_id=0x200)).decode(cid, data), DriveCmd)
    with pytest.raises(ConfigError, match="drive_cmd_id"):
        ProtocolConfig(drive_cmd_id=0x800)


def _drive_frames(n: int, flags: int = 1) -> list[bytes]:
    tx = Codec()
    return [tx.encode_drive_cmd(1.0, flags, k)[1] for k in range(n)]


def test_replayed_old_frame_is_rejected_out_of_sequence_and_a_restarted_sender_is_followed():
    from drivers.protocol_v1.codec import MAX_GAP, RESYNC_AFTER
    rx = Codec(role="rig")
    frames = _drive_frames(301)
    for d in frames[:100]:
        assert isinstance(rx.decode(0x110, d), DriveCmd)
    assert rx.decode(0x110, frames[40]).reason == Reason.OUT_OF_SEQUENCE     # a replay of an old frame
    assert rx.decode(0x110, frames[99]).reason == Reason.STALE_COUNTER       # the latest one again
    assert isinstance(rx.decode(0x110, frames[99 + MAX_GAP]), DriveCmd)   # a step of MAX_GAP: still loss
    assert rx.stats.lost == MAX_GAP - 1
    for d in frames[100 + MAX_GAP:301]:                # on to counter 300 & 0xFF = 44
        assert isinstance(rx.decode(0x110, d), DriveCmd)
    # a restarted sender: its counters start again at 0; followed after RESYNC_AFTER in a row
    restarted = _drive_frames(RESYNC_AFTER + 1)
    for d in restarted[:RESYNC_AFTER - 1]:
        assert rx.decode(0x110, d).reason == Reason.OUT_OF_SEQUENCE
    assert isinstance(rx.decode(0x110, restarted[RESYNC_AFTER - 1]), DriveCmd)
    assert isinstance(rx.decode(0x110, restarted[RESYNC_AFTER]), DriveCmd) and rx.stats.resyncs == 1


def test_a_stop_is_accepted_whatever_its_counter_but_never_with_a_bad_crc():
    rx = Codec(role="rig")
    enables = _drive_frames(10)
    for d in enables:
        rx.decode(0x110, d)
    tx = Codec()
    for flags in (0x04 | 0x01, 0x00):                 # QUICK_STOP (even with ENABLE), and plain disable
        for _ in range(10 - 1):
            tx.encode_drive_cmd(0.0, flags, 0)
        cid, stop = tx.encode_drive_cmd(0.0, flags, 0)   # counter 9: the same as the last ENABLE
        f = rx.decode(cid, stop)
        assert isinstance(f, DriveCmd) and f.flags == flags, f
        bad = bytearray(stop)
        bad[7] ^= 0xFF
        assert rx.decode(cid, bytes(bad)).reason == Reason.BAD_CRC
        tx = Codec()
    assert rx.stats.stops_out_of_turn == 2
    cid, enable = Codec().encode_drive_cmd(1.0, 1, 0)      # an ENABLE out of turn is still refused
    assert rx.decode(cid, enable).reason == Reason.OUT_OF_SEQUENCE


def test_frames_built_with_cantools_and_the_helper_are_accepted_by_the_codec_and_by_the_rig():
    from drivers.protocol_v1.cantools_helper import Sealer
    from drivers.protocol_v1.codec import Codec, DriveCmd, EncoderFrame, PsdFrame, RigStatusFrame
    sealer = Sealer(start=250)                      # and across the counter's wrap
    rig = Codec(role="rig")                         # the virtual rig decodes DRIVE_CMD with this
    ctl = Codec(role="controller")
    msg = DBC.get_message_by_name("DRIVE_CMD")
    for k in range(12):
        data = sealer.encode(msg, {"current_cmd": 0.25 * k, "enable": 1, "fault_reset": 0, "quick_stop": 0,
                                   "reserved": 0, "cycle": k})
        f = rig.decode(msg.frame_id, data)
        assert isinstance(f, DriveCmd), f
        assert abs(f.current_cmd - 0.25 * k) < 1e-9 and f.cycle == k
    for name, typ, sig in (("ENCODER", EncoderFrame, {"position": 123456, "drive_enabled": 1, "fault": 0,
                                                      "watchdog_tripped": 0, "current_limited": 0, "travel_limit": 0,
                                                      "echo": 7}),
                           ("PSD_ANGLE", PsdFrame, {"sway_angle": 0.0123, "valid": 1, "out_of_range": 0, "reserved": 0}),
                           ("RIG_STATUS", RigStatusFrame, {"state": 2, "fault_code": 0, "measured_current": 1.5,
                                                           "rejected_frames": 0})):
        m = DBC.get_message_by_name(name)
        for _ in range(3):
            assert isinstance(ctl.decode(m.frame_id, sealer.encode(m, sig)), typ), name
    assert sum(rig.stats.rejected.values()) == sum(ctl.stats.rejected.values()) == 0
    # without the helper a cantools frame is rejected: the CRC is the codec's whole point
    bad = msg.encode({"current_cmd": 1.0, "enable": 1, "fault_reset": 0, "quick_stop": 0, "reserved": 0, "cycle": 0,
                      "counter": 5, "crc": 0})
    assert not isinstance(Codec(role="rig").decode(msg.frame_id, bad), DriveCmd)


def test_the_dbc_states_cycle_times_and_describes_counter_and_crc():
    for m in DBC.messages:
        assert m.cycle_time in (1, 100), m.name
        sigs = {s.name: s for s in m.signals}
        assert "Rolling counter" in sigs["counter"].comment and "CRC-8/SAE-J1850" in sigs["crc"].comment


@pytest.mark.parametrize("byte, value", [(3, 0x01), (3, 0x80), (2, 0x08)])
def test_a_drive_cmd_with_a_reserved_bit_set_is_rejected_even_with_a_good_crc(byte, value):
    """Bytes 2 (flags: bits 3-7 reserved) and 3 (reserved) must be zero: a frame that sets them was
    built for another protocol version or by someone else, and its CRC alone does not make it ours."""
    can_id, data = Codec().encode_drive_cmd(1.0, 1, 7)
    bad = bytearray(data)
    bad[byte] |= value
    bad[7] = frame_crc(can_id, bytes(bad[:7]))
    rx = Codec()
    assert isinstance(rx.decode(can_id, bytes(bad)), Rejection)
    assert rx.stats.rejected[Reason.OUT_OF_RANGE.value] == 1
