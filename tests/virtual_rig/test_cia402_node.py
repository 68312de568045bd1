"""The strict emulated CiA 402 drive (virtual_rig/cia402_node.py) in this process (cia402_harness):
its stop reactions against the physics (a ramp ends in v^2 / 2a, a disabled axis coasts), its
watchdog through the consumer heartbeat, and the controller's start-up (drivers/cia402/device.py)
against it in each of the ways real drives differ. Across processes: tests/hil/process/test_lab_rig.py;
an independent client written from the standard: test_cia402_conformance.py."""
import math
import struct
import time
from pathlib import Path

import canopen
import pytest

from drivers.cia402 import profile as p402
from drivers.cia402.device import DEFAULT_EDS, Cia402Drive, plan
from drivers.cia402.profile import State
from drivers.device import DeviceError, DriveCommand, Port
from tests.virtual_rig.cia402_harness import Harness, eds_without, lab_config

EDS_DIR = Path(__file__).resolve().parents[1] / "data" / "eds"
RAD_PER_INC = 2 * math.pi / 819200


class Client:
    """A canopen master on the harness bus, for SDO set-up the way any master does it."""

    def __init__(self, h: Harness, node_id: int = 1, eds=DEFAULT_EDS):
        self.net = canopen.Network(h.bus)
        self.net.notifier = None
        self.node = canopen.RemoteNode(node_id, str(eds))
        self.net.add_node(self.node)
        self.node.sdo.RESPONSE_TIMEOUT = 0.5
        h.rig.listeners.append(lambda m: self.net.notify(m.arbitration_id, m.data, m.timestamp))

    def sdo(self, index: int, value: int | None = None, sub: int = 0):
        obj = self.node.sdo[index]
        var = obj[sub] if hasattr(obj.od, "subindices") else obj
        if value is None:
            return var.raw
        var.raw = value


def enabled_at_speed(h: Harness, c: Client, permille: int = 250, seconds: float = 0.6) -> float:
    """OPERATION ENABLED in cyclic synchronous torque by SDO, accelerate; returns the crank rate [rad/s]."""
    h.clock = lambda: h.rig.plant.state.t
    c.sdo(0x6060, 10)
    for cw in (0x06, 0x07, 0x0F):
        c.sdo(0x6040, cw)
    assert h.node.state is State.OPERATION_ENABLED
    c.sdo(0x6071, permille)
    h.step(seconds)
    c.sdo(0x6071, 0)
    return h.rig.plant.state.q_dot


@pytest.mark.parametrize("code, end", [(2, State.SWITCH_ON_DISABLED), (6, State.QUICK_STOP_ACTIVE),
                                       (1, State.SWITCH_ON_DISABLED), (5, State.QUICK_STOP_ACTIVE)])
def test_a_quick_stop_at_full_speed_ends_in_the_ramps_distance(code, end):
    h = Harness(lab_config())
    c = Client(h)
    c.sdo(0x605A, code)
    decel_obj = 0x6085 if code in (2, 6) else 0x6084
    a = c.sdo(decel_obj) * RAD_PER_INC                      # [rad/s^2] at the crank
    v0 = enabled_at_speed(h, c)
    assert v0 > 0.3                                         # full speed for this rig: ~0.3-0.5 m/s at the trolley
    q0 = h.rig.plant.state.q
    c.sdo(0x6040, 0x0002)
    assert h.node.state is State.QUICK_STOP_ACTIVE
    traj = h.step(1.5)
    ramp = v0 * v0 / (2 * a)
    travelled = traj[-1][0] - q0
    assert abs(travelled - ramp) < 0.10 * ramp, (travelled, ramp)   # the ramp, tracked by the drive's speed loop
    assert abs(traj[-1][1]) < 0.02 and h.node.state is end
    sw = c.sdo(0x6041)
    assert p402.decode_statusword(sw) is end
    if end is State.QUICK_STOP_ACTIVE:
        assert sw & p402.SW_TARGET_REACHED                  # the axis has stopped
        c.sdo(0x6040, 0x0F)
        assert h.node.state is State.OPERATION_ENABLED      # transition 16 (codes 5-8 only)


@pytest.mark.parametrize("brake", [False, True])
def test_disable_voltage_cuts_the_power_stage_the_axis_coasts_unless_the_drive_has_a_holding_brake(brake):
    h = Harness(lab_config(drive={"holding_brake": brake}))
    c = Client(h)
    a = c.sdo(0x6085) * RAD_PER_INC
    v0 = enabled_at_speed(h, c)
    q0 = h.rig.plant.state.q
    c.sdo(0x6040, 0x0000)                                    # disable voltage: transition 9
    assert h.node.state is State.SWITCH_ON_DISABLED
    traj = h.step(0.5)
    assert all(i == 0.0 for _, _, i in traj)                 # no braking current: power is off
    if brake:
        assert h.rig.drive.brake and abs(traj[-1][1]) < 1e-9
    else:
        # only the rail's friction and damping slow it: it runs far beyond the quick stop ramp's distance
        assert traj[-1][0] - q0 > 3 * v0 * v0 / (2 * a)


def test_the_consumer_heartbeat_removes_torque_within_two_heartbeat_periods_once_the_master_stops():
    exp = lab_config()
    cfg = exp.device.cia402
    h = Harness(exp)
    c = Client(h)
    c.sdo(0x1016, cfg.master_node_id << 16 | cfg.consumer_heartbeat_ms, sub=1)
    c.sdo(0x6007, 3)
    enabled_at_speed(h, c, permille=40, seconds=0.05)
    c.sdo(0x6071, 40)
    period = cfg.master_heartbeat_ms / 1000
    master_hb = 0x700 + cfg.master_node_id
    t_last = None
    for k in range(40):                                      # 2 s of heartbeats, then the master dies
        hb = struct.pack("B", 0x05)
        h.node.on_frame(_frame(master_hb, hb), h.rig.plant.state.t)
        t_last = h.rig.plant.state.t
        h.step(period)
        assert h.node.state is State.OPERATION_ENABLED       # fed: no reaction
    t_stop = None
    for _ in range(400):
        h.step(0.001)
        if h.node.state is not State.OPERATION_ENABLED:
            t_stop = h.rig.plant.state.t
            break
    assert t_stop is not None and h.node.state is State.QUICK_STOP_ACTIVE    # 0x6007 = 3
    assert t_stop - t_last <= 2 * period and t_stop - t_last >= cfg.consumer_heartbeat_ms / 1000
    assert [m.data[:2] for m in h.sent(0x81)][-1] == b"\x30\x81"              # EMCY 0x8130
    # without 0x1016 configured the same silence does nothing
    h2 = Harness(exp)
    c2 = Client(h2)
    enabled_at_speed(h2, c2, permille=40, seconds=0.05)
    h2.step(0.5)
    assert h2.node.state is State.OPERATION_ENABLED and not h2.sent(0x81)


def _frame(cid, data):
    import can
    return can.Message(arbitration_id=cid, data=data, is_extended_id=False)


# -- the controller's start-up against the drive -----------------------------------------------------
def start(h: Harness, exp, timeout: float = 5.0) -> Cia402Drive:
    d = Cia402Drive(exp, Port(h.bus))
    d.start(time.monotonic() + timeout)
    return d


def enable(h: Harness, d: Cia402Drive, current: float = 0.0) -> None:
    sync = exp_sync(h)
    for k in range(6):
        d.command(DriveCommand(current, enable=True), k)
        h.bus.send(sync)
        h.step(0.001)                              # the power stage applies it; the next TPDO reports it
        while (m := h.bus.recv(0.0)) is not None:
            d.handle(m, time.monotonic())


def exp_sync(h):
    return _frame(h.rig.exp.device.sync.cob_id, b"")


def test_start_up_reads_the_scaling_configures_the_watchdog_and_the_drive_applies_the_torque_asked_for():
    exp = lab_config()
    h = Harness(exp)
    d = start(h, exp)
    node = h.node
    assert d.rated_torque == pytest.approx(1.236) and d.mode is p402.Mode.CYCLIC_SYNC_TORQUE
    assert node._u(0x1016, 1) == 127 << 16 | 125 and node._u(0x6007) == 3 and node._u(0x605A) == 2
    assert d.mapping["TxPDO1_node1"] == ["0x6041:0/16", "0x6064:0/32", "0x6078:0/16"]
    assert d.mapping["RxPDO1_node1"] == ["0x6040:0/16", "0x6071:0/16"]
    assert node.nmt == "OPERATIONAL"
    enable(h, d, current=6.0)
    assert node.state is State.OPERATION_ENABLED
    assert h.rig.drive.current_cmd == pytest.approx(6.0, abs=0.05)        # 6 A at the motor, through 0x6076
    assert d.current_actual == pytest.approx(6.0, abs=0.05)
    assert h.sent(0x700 + 127) == [] and d.master_heartbeats > 0           # the controller's heartbeat goes out


def test_a_drive_whose_rated_torque_is_not_kt_times_rated_current_is_refused_naming_the_three_numbers():
    exp = lab_config(drive={"rated_torque_mNm": 1000})
    with pytest.raises(DeviceError) as e:
        start(Harness(exp), exp)
    assert "1000 mN m" in str(e.value) and "30000 mA" in str(e.value) and "0.0412" in str(e.value)


def test_a_rated_torque_that_fits_kt_is_used_for_the_scaling():
    # a drive set up for a 20 A rated current: 0x6076 = 824 mN m, 0x6075 = 20 000 mA; the same K_t
    exp = lab_config(drive={"rated_torque_mNm": 824}, cia402={"rated_current": 20.0})
    h = Harness(exp)
    h.node.od[0x6075].default = 20000
    d = start(h, exp)
    enable(h, d, current=6.0)
    assert d.rated_torque == pytest.approx(0.824)
    assert h.rig.drive.current_cmd == pytest.approx(6.0, abs=0.05)


@pytest.mark.parametrize("torque", [False, True])
def test_a_fixed_mapping_that_carries_the_objects_is_used_as_the_drive_has_it(torque):
    exp = lab_config(drive={"fixed_mapping": True, "fixed_tpdo_torque": torque})
    h = Harness(exp)
    d = start(h, exp)
    assert any("fixed mapping" in s for s in d.startup)
    third = "0x6077:0/16" if torque else "0x6078:0/16"
    assert d.mapping["TxPDO1_node1"] == ["0x6041:0/16", "0x6064:0/32", third]
    enable(h, d, current=6.0)
    assert d.current_actual == pytest.approx(6.0, abs=0.05)          # decoded by the mapping in force


def test_a_fixed_mapping_without_the_needed_objects_is_refused_naming_them():
    exp = lab_config(drive={"fixed_mapping": True})
    h = Harness(exp)
    h.node.od[0x1A00][2].default = 0x606C0020                     # velocity actual where position actual should be
    with pytest.raises(DeviceError, match=r"TPDO1 lacks 0x6064 \(position actual\)"):
        start(h, exp)


def test_profile_torque_only_drive_gets_profile_torque():
    exp = lab_config(drive={"modes": "pt"})
    d = start(Harness(exp), exp)
    assert d.mode is p402.Mode.PROFILE_TORQUE
    exp = lab_config(drive={"modes": "pt"}, cia402={"mode": "cst"})
    with pytest.raises(DeviceError, match="0x6502 = 0x00000008 has no cst"):
        start(Harness(exp), exp)


def test_a_drive_that_needs_0x60c2_faults_at_enable_unless_the_startup_sdo_writes_it():
    exp = lab_config(drive={"requires_interpolation_period": True})
    h = Harness(exp)
    d = start(h, exp)
    enable(h, d)
    assert h.node.state is State.FAULT and h.sent(0x81)[-1].data[:2] == b"\x20\x63"    # EMCY 0x6320
    exp = lab_config(drive={"requires_interpolation_period": True}, cia402={"startup_sdo": [[0x60C2, 1, 1],
                                                                                           [0x60C2, 2, -3]]})
    h = Harness(exp)
    d = start(h, exp)
    assert "0x60C2:1 = 1" in d.startup and "0x60C2:2 = -3" in d.startup
    enable(h, d)
    assert h.node.state is State.OPERATION_ENABLED


def test_a_startup_write_the_drive_refuses_is_named():
    exp = lab_config(cia402={"startup_sdo": [[0x605A, 0, 12]]})
    with pytest.raises(DeviceError, match=r"startup_sdo write 0x605A:0 = 12: SDO abort"):
        start(Harness(exp), exp)


def test_an_eds_without_0x6502_tries_the_mode_and_checks_0x6061(tmp_path):
    eds = tmp_path / "no6502.eds"
    eds.write_text(eds_without(DEFAULT_EDS.read_text(), "6502"))
    exp = lab_config(cia402={"eds": str(eds)})
    d = start(Harness(exp), exp)
    assert d.mode is p402.Mode.CYCLIC_SYNC_TORQUE and any("0x6061 shows it" in s for s in d.startup)


def test_without_a_consumer_heartbeat_the_run_refuses_unless_the_toml_says_the_drive_has_its_own(tmp_path):
    eds = tmp_path / "no1016.eds"
    eds.write_text(eds_without(DEFAULT_EDS.read_text(), "1016"))
    exp = lab_config(cia402={"eds": str(eds)})
    with pytest.raises(DeviceError, match="0x1016 .consumer heartbeat time"):
        start(Harness(exp), exp)
    exp = lab_config(cia402={"eds": str(eds), "drive_has_own_watchdog": True})
    d = start(Harness(exp), exp)
    assert "drive_has_own_watchdog" in d.watchdog


def test_a_wrong_node_id_is_answered_within_3_s_with_the_node_ids_on_the_bus():
    exp = lab_config()
    h = Harness(exp)                                               # the drive is node 1
    wrong = lab_config(cia402={"node_id": 5})
    t0 = time.monotonic()
    with pytest.raises(DeviceError) as e:
        start(h, wrong, timeout=30.0)
    assert time.monotonic() - t0 < 3.5
    assert "node ids heard on the bus: 1" in str(e.value) and "node_id = 5" in str(e.value)


# -- real vendors' EDS files (tests/data/eds, SOURCES.md) -------------------------------------------
VENDORS = {
    # file: what the start-up plan must name as missing (checked against SOURCES.md's tables)
    "technosoft_ipos.eds": ["0x6075", "0x6076", "0x1016", "a torque mode in supported drive modes 0x6502"],
    "schunk_prl120.eds": ["0x6071", "0x6076"],
    "faulhaber_mcbl300x_co.eds": ["0x6071", "0x6075", "0x6076", "0x6502"],
}


@pytest.mark.parametrize("name", sorted(VENDORS))
def test_real_vendor_eds_files_get_a_refusal_that_names_each_missing_object(name):
    path = EDS_DIR / name
    od = canopen.import_od(str(path), 1)
    cfg = lab_config(cia402={"eds": str(path)}).device.cia402
    with pytest.raises(DeviceError) as e:
        plan(od, cfg)
    text = str(e.value)
    for missing in VENDORS[name]:
        assert missing in text, (missing, text)
    for present in ("0x6040", "0x6041", "0x6064"):                  # all three have these: not named as missing
        assert f"lacks {present}" not in text and f"; {present} (" not in text
    # the strict emulated drive built from the same EDS boots, answers SDO, and the controller's
    # start-up against it ends in the same refusal before it writes anything
    exp = lab_config(cia402={"eds": str(path)})
    h = Harness(exp)
    assert h.sent(0x701)[0].data == b"\x00"
    c = Client(h, eds=path)
    assert c.sdo(0x1000) & 0xFFFF == 402
    with pytest.raises(DeviceError) as e2:
        start(h, exp)
    assert str(e2.value) == text
    assert not [m for m in h.rig.sent if m.arbitration_id == 0x581 and m.data[0] == 0x60]   # no download answered


def test_the_shipped_emulated_drive_eds_passes_the_plan():
    cfg = lab_config().device.cia402
    lines = plan(canopen.import_od(str(DEFAULT_EDS), 1), cfg)
    assert any("0x6078 current actual" in s for s in lines) and any("0x1016" in s for s in lines)


def test_torque_is_scaled_by_the_drives_own_rated_torque_within_the_tolerance():
    # 0x6076 = 1270 mN m: K_t 0.04233 N m/A by the drive's data, 2.8 % from the TOML's 0.0412, accepted;
    # the drive makes its torque with the motor's real K_t, so only 0x6076's unit gives 6 A for 6 A
    exp = lab_config(drive={"rated_torque_mNm": 1270})
    h = Harness(exp)
    d = start(h, exp)
    enable(h, d, current=6.0)
    assert d.rated_torque == pytest.approx(1.270)
    assert h.rig.drive.current_cmd == pytest.approx(6.0, abs=0.04)          # per mille of 0x6075 would give 6.17 A


class _Quiet:
    """A sway sensor that is always there (the stop only concerns the drive)."""
    rx_ids = frozenset()
    sampled_on_sync = False
    name = "quiet"

    def update(self, r, roles, now):
        pass

    def on_sync(self):
        pass

    def stop(self):
        pass

    def stats(self):
        return {}


def test_the_stop_holds_the_quick_stop_until_the_ramp_has_ended_and_only_then_disables():
    import threading
    from drivers.device import DeviceSet
    # here the rig's clock is the plant's, faster than the wall clock the controller's heartbeat keeps:
    # a consumer time the test cannot trip (the heartbeat has its own test above)
    exp = lab_config(cia402={"consumer_heartbeat_ms": 65000, "master_heartbeat_ms": 1000, "stop_timeout_s": 30.0})
    h = Harness(exp)
    d = start(h, exp)
    ds = DeviceSet(h.bus, d, _Quiet(), d.port)
    ds.sync_cob_id = exp.device.sync.cob_id
    h.clock = lambda: h.rig.plant.state.t
    c = Client(h)
    a = c.sdo(0x6085) * RAD_PER_INC
    enable(h, d, current=20.0)
    for k in range(250):                         # 0.5 s at 20 A, the controller commanding every 2 ms
        d.command(DriveCommand(20.0, enable=True), k)
        h.bus.send(exp_sync(h))
        h.step(0.002)
        while (m := h.bus.recv(0.0)) is not None:
            d.handle(m, time.monotonic())
    assert h.node.state is State.OPERATION_ENABLED
    v0, q0 = h.rig.plant.state.q_dot, h.rig.plant.state.q
    states = []
    t = threading.Thread(target=ds.stop)
    t.start()
    while t.is_alive():                          # the rig's clock runs while the controller stops the drive
        h.step(0.002)
        states.append(h.node.state)
        time.sleep(0.0005)
    t.join()
    h.step(0.5)
    assert State.QUICK_STOP_ACTIVE in states
    travelled = h.rig.plant.state.q - q0
    assert v0 > 0.3 and travelled < 1.25 * v0 * v0 / (2 * a), (travelled, v0 * v0 / (2 * a))   # a ramp, not a coast
    assert h.node.state is State.SWITCH_ON_DISABLED and h.rig.drive.ramp_done
