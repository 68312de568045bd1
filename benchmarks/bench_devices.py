"""Per-cycle cost of each device backend's receive path, in process, no bus: one control period's
frames handed to the DeviceSet, then the Reading built (what the loop does every cycle).

    .venv/bin/python benchmarks/bench_devices.py

protocol v1: ENCODER + PSD_ANGLE (+ RIG_STATUS every 100th cycle); CiA 402 + DBC: TPDO1 + the PSD
page-0 frame (+ a heartbeat every 50th cycle). Medians of 7 rounds of 20 000 cycles, and the ratio
to protocol v1 measured in the same run; cantools' own decode of the DBC frame for comparison.
"""
from __future__ import annotations

import json
import statistics
import time
from pathlib import Path

import can
import cantools

from drivers.cia402.device import _TPDO
from drivers.device import open_devices
from drivers.protocol_v1.codec import Codec
from hil.config import load_config

ROOT = Path(__file__).resolve().parents[1]


class NullBus:
    def send(self, msg, timeout=None):
        pass

    def recv(self, timeout=None):
        return None


def v1_frames(exp, n):
    c = Codec(exp.protocol)
    out = []
    for k in range(n):
        cyc = [c.encode_encoder(1000 + k, 1, k & 0xFF), c.encode_psd(100 + k % 50, 1)]
        if k % 100 == 0:
            cyc.append(c.encode_rig_status(2, 0, 1.0, 0))
        out.append([can.Message(arbitration_id=i, data=d, is_extended_id=False, timestamp=k * 1e-3) for i, d in cyc])
    return out


def lab_frames(exp, n):
    from virtual_rig.nodes import DbcPsdNode

    class Rig:                      # just enough of a rig for the PSD node to encode with
        def __init__(self):
            self.exp, self.sent = exp.rig_process(), []

        def send(self, cid, data, ext=False):
            self.sent.append(can.Message(arbitration_id=cid, data=data, is_extended_id=ext))

    rig = Rig()
    node = DbcPsdNode(rig)

    class S:
        angle_urad, valid, out_of_range = 1234, True, False
    out = []
    for k in range(n):
        node.publish(S, True)
        psd = rig.sent.pop()
        cyc = [can.Message(arbitration_id=0x181, data=_TPDO.pack(0x0227, 1000 + k, 100), is_extended_id=False), psd]
        if k % 50 == 0:
            cyc.append(can.Message(arbitration_id=0x701, data=b"\x05", is_extended_id=False))
        out.append(cyc)
    return out


def cost_us(devices, frames) -> float:
    t0 = time.perf_counter()
    for k, cyc in enumerate(frames):
        now = k * 1e-3
        for m in cyc:
            devices.handle(m, now)
        devices.read(now)
    return (time.perf_counter() - t0) / len(frames) * 1e6


def main(rounds: int = 7, n: int = 20_000) -> dict:
    v1 = load_config(None)
    lab = load_config(ROOT / "examples" / "lab.toml")
    sets = {"protocol_v1": (open_devices(NullBus(), v1), v1_frames(v1, n)),
            "cia402+dbc": (open_devices(NullBus(), lab), lab_frames(lab, n))}
    sets["cia402+dbc"][0].drive._started = False        # no heartbeat clock in this synthetic run
    db = cantools.database.load_file(str(ROOT / "examples" / "lab_psd.dbc"))
    msg = db.get_message_by_name("PSD_CAMERA")
    psd_data = [cyc[1].data for cyc in sets["cia402+dbc"][1][:n]]
    got: dict[str, list[float]] = {k: [] for k in (*sets, "cantools decode of the PSD frame")}
    for _ in range(rounds):
        for name, (dev, frames) in sets.items():
            got[name].append(cost_us(dev, frames))
        t0 = time.perf_counter()
        for d in psd_data:
            msg.decode(d)
        got["cantools decode of the PSD frame"].append((time.perf_counter() - t0) / n * 1e6)
    med = {k: round(statistics.median(v), 2) for k, v in got.items()}
    res = {"per_cycle_us_median": med,
           "ratio_to_protocol_v1": {k: round(v / med["protocol_v1"], 2) for k, v in med.items()}}
    print(json.dumps(res, indent=1))
    return res


if __name__ == "__main__":
    main()
