"""The emulated CiA 402 drive (virtual_rig/cia402_node.py) in this process, on an in-memory bus,
with the rig's real plant and power stage: fast, deterministic checks of the drive against the
standard, and of the controller's start-up (drivers/cia402/device.py) against the drive."""
from __future__ import annotations

import dataclasses
import queue
import threading
import time
from types import SimpleNamespace

import can

from hil.config import load_config
from runtime.config import RealtimeConfig
from tests.drivers.test_dbc_sensor import LAB
from virtual_rig.drive import DriveModel
from virtual_rig.plant import CranePlant
from virtual_rig.sensors import PsdCamera


def lab_config(drive=None, cia402=None, **device):
    """examples/lab.toml with [drive.cia402] (the emulation's variant) and [device.cia402] replaced."""
    exp = load_config(LAB)
    if drive:
        exp = dataclasses.replace(exp, drive=dataclasses.replace(
            exp.drive, cia402=dataclasses.replace(exp.drive.cia402, **drive)))
    if cia402 or device:
        dev = exp.device
        exp = dataclasses.replace(exp, device=dataclasses.replace(
            dev, cia402=dataclasses.replace(dev.cia402, **(cia402 or {})), **device))
    return exp


class FakeRig:
    """What a node needs of virtual_rig/process.py's RigProcess: the plant, the drive model, send()."""

    def __init__(self, exp, lockstep: bool = False):
        rp = exp.rig_process()
        self.exp = dataclasses.replace(rp, realtime=RealtimeConfig())
        self.plant = CranePlant(rp.rig, None)
        self.camera = PsdCamera(rp.psd)
        self.drive = DriveModel(rp.drive, rp.rig.travel_min, rp.rig.travel_max)
        self.run_cfg = SimpleNamespace(lockstep=lockstep)
        self.sync_on, self.syncs, self.heartbeat_lost = True, 0, False
        self.sync_id = exp.device.sync.cob_id
        self.sent: list[can.Message] = []
        self.listeners: list = []
        self.encoder_frames = 0
        self.last_flags = None
        self.t_enable = None

    def send(self, can_id: int, data: bytes, extended: bool = False) -> None:
        msg = can.Message(arbitration_id=can_id, data=data, is_extended_id=extended, timestamp=time.monotonic())
        self.sent.append(msg)
        for f in self.listeners:
            f(msg)

    def apply(self, command) -> None:
        command()

    def arrival(self, msg, t: float) -> float:
        return t                     # frames reach the node at once here


class Harness:
    """The drive node on a bus a controller (or a test) can open: frames sent on `bus` reach the node
    at once; the node's frames come back through `bus.recv`. `step(dt)` advances the plant."""

    def __init__(self, exp, lockstep: bool = False):
        from virtual_rig.cia402_node import Cia402Node
        self.rig = FakeRig(exp, lockstep)
        self.node = Cia402Node(self.rig)
        self.lock = threading.RLock()
        self.rx: queue.Queue = queue.Queue()
        self.rig.listeners.append(self.rx.put)
        self.bus = _Bus(self)
        self.clock = time.monotonic
        self.node.periodic(self.clock())                  # power-on: boot-up

    def deliver(self, msg: can.Message) -> None:
        with self.lock:
            now = self.clock()
            if msg.arbitration_id == self.rig.sync_id:
                self.rig.syncs += 1
                self.node.on_sync(now)
                self.node.publish(None, True)
            else:
                self.node.on_frame(msg, now)
            self.node.periodic(now)

    def sent(self, can_id: int) -> list[can.Message]:
        return [m for m in self.rig.sent if m.arbitration_id == can_id]

    def step(self, seconds: float, dt: float = 0.001, sync: bool = False) -> list[tuple]:
        """Advance the plant with the drive's current; optionally a SYNC every step. Returns
        (crank angle, crank rate, current) per step."""
        out = []
        for _ in range(round(seconds / dt)):
            with self.lock:
                p, d = self.rig.plant, self.rig.drive
                i = d.output(p.trolley_position, p.state.at_stop, p.state.q_dot, dt)
                p.step(i, dt, brake=d.brake)
                self.node.periodic(p.state.t)
                if sync:
                    self.rig.syncs += 1
                    self.node.on_sync(p.state.t)
                    self.node.publish(None, True)
                out.append((p.state.q, p.state.q_dot, i))
        return out


class _Bus(can.BusABC):
    def __init__(self, h: Harness):
        self.h = h
        self.channel_info = "in-process CiA 402 drive"
        super().__init__(channel=None)

    def send(self, msg, timeout=None):
        self.h.deliver(msg)

    def _recv_internal(self, timeout):
        with self.h.lock:
            self.h.node.periodic(self.h.clock())
        try:
            return self.h.rx.get(timeout=min(timeout if timeout is not None else 0.01, 0.01)), False
        except queue.Empty:
            return None, False


def eds_without(eds: str, index: str) -> str:
    """An EDS text without object `index` (its sections and its line in the object lists): a drive
    that lacks it."""
    out, skip = [], False
    for line in eds.splitlines():
        if line.startswith("["):
            skip = line[1:].upper().startswith(index.upper())
        if not skip and not line.strip().upper().endswith("=0X" + index.upper()):
            out.append(line)
    return "\n".join(out) + "\n"
