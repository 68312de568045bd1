"""The device interface without processes: routing, SYNC after the command, bus faults, registry."""
import can
import pytest

from controller.errors import ConfigError
from drivers.device import (BACKENDS, DISABLE, QUICK_STOP, Device, DeviceError, DeviceSet, DriveCommand, Port,
                            Reading, backend_class)


class Fake(Device):
    name = "fake"

    def __init__(self, ids, port=None):
        self.rx_ids = frozenset(ids)
        self.port, self.seen, self.syncs, self.cmds, self.stopped = port, [], 0, [], False

    def handle(self, msg, now):
        self.seen.append(msg.arbitration_id)

    def update(self, r, roles, now):
        r.alarm = None

    def command(self, cmd, cycle):
        self.cmds.append(cmd)
        self.port.send(0x200, b"\x00")
        return len(self.cmds)

    def on_sync(self):
        self.syncs += 1

    def stop(self):
        self.stopped = True


class Wire:
    """A bus that records what is sent and can be told to fail."""

    def __init__(self, fail=False):
        self.sent, self.fail = [], fail

    def send(self, msg, timeout=None):
        if self.fail:
            raise can.CanOperationError("Transmit buffer full")
        self.sent.append(msg)

    def recv(self, timeout=None):
        return None


def make(fail=False, sync=None):
    wire = Wire(fail)
    port = Port(wire)
    drive, sensor = Fake({0x181, 0x701}, port), Fake({0x2A5})
    ds = DeviceSet(wire, drive, sensor, port)
    ds.sync_cob_id = sync
    return ds, wire, drive, sensor


def test_frames_go_to_the_backend_that_owns_the_id_and_the_rest_is_counted():
    ds, _, drive, sensor = make()
    for cid in (0x181, 0x2A5, 0x701, 0x123):
        ds.handle(can.Message(arbitration_id=cid, data=b"", is_extended_id=False), 0.0)
    assert drive.seen == [0x181, 0x701] and sensor.seen == [0x2A5] and ds.frames_ignored == 1


def test_two_backends_claiming_one_id_is_refused():
    with pytest.raises(DeviceError, match="0x181 is claimed by both"):
        DeviceSet(Wire(), Fake({0x181}), Fake({0x181}))


def test_sync_follows_every_command_and_backends_hear_of_it():
    ds, wire, drive, sensor = make(sync=0x080)
    assert ds.command(DriveCommand(1.0, enable=True), 0) == 1
    assert [m.arbitration_id for m in wire.sent] == [0x200, 0x080] and len(wire.sent[1].data) == 0
    assert drive.syncs == sensor.syncs == 1
    ds.keepalive(10.0)
    ds.keepalive(10.005)                                   # at most every 10 ms
    assert drive.cmds[-1] == DISABLE and len(drive.cmds) == 2
    ds2, wire2, _, _ = make()
    ds2.command(DISABLE)
    ds2.keepalive(10.0)                                    # without SYNC nothing is sent outside the cycle
    assert [m.arbitration_id for m in wire2.sent] == [0x200]


def test_stop_sends_quick_stop_then_disable_and_stops_every_backend():
    ds, wire, drive, sensor = make()
    ds.stop()
    assert drive.cmds == [QUICK_STOP, DISABLE] and drive.stopped and sensor.stopped


@pytest.mark.parametrize("cls, d1, expect", [
    (0x040, 0x00, "CAN bus-off"),
    (0x004, 0x20, "error-passive (tx"),
    (0x004, 0x10, "error-passive (rx"),
    (0x004, 0x08, None),                 # tx warning: counted, not a stop
    (0x002, 0x00, None),                 # lost arbitration: counted
])
def test_error_frames_are_counted_and_bus_off_or_passive_stops(cls, d1, expect):
    ds, *_ = make()
    ds.handle(can.Message(arbitration_id=cls, data=bytes([0, d1, 0, 0, 0, 0, 0, 0]), is_error_frame=True), 0.0)
    r = ds.read(0.0)
    assert ds.error_frames == 1 and ds.stats()["error_frames"] == 1
    assert (r.alarm is None) if expect is None else (expect in r.alarm)


def test_a_failed_send_is_counted_and_stops_the_run():
    ds, *_ = make(fail=True)
    ds.command(DriveCommand(5.0, enable=True))
    r = ds.read(0.0)
    assert ds.port.send_errors == 1 and "CAN send failed 1 time(s) (last: CanOperationError: Transmit buffer full)" in r.alarm


def test_registry_names_and_roles():
    assert set(BACKENDS) == {"protocol_v1", "cia402", "dbc"}
    with pytest.raises(ConfigError, match="unknown device backend"):
        backend_class("nosuch", "drive", "device.drive")
    with pytest.raises(ConfigError, match="cannot serve as drive"):
        backend_class("dbc", "drive", "device.drive")
    assert backend_class("cia402", "drive", "device.drive").__name__ == "Cia402Drive"


def test_reading_defaults_say_nothing_was_heard():
    r = Reading()
    assert r.crank_angle.count == 0 and r.sway_angle.age(0.0) == float("inf") and r.answered is None


def test_a_sync_sensor_silent_for_longer_than_64_syncs_is_still_measured_from_its_first_unanswered_sync():
    """The pending list held 64 SYNC times: a timeout above 64 periods never tripped (issue 18.12)."""
    from drivers.device import Sample
    s = Sample(sync_driven=True, period=0.001)
    for k in range(1000):                  # 1 s of SYNCs at 1 kHz, none answered
        s.pending.append(10.0 + k * 0.001)
    assert abs(s.silence(11.0) - 1.0) < 1e-9
