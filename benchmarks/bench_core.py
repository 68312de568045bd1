"""Benchmarks of the core and the codec; results go to docs/performance.md.

    python benchmarks/bench_core.py

Ratios are measured in the same run; machine noise affects both sides alike.
"""
from __future__ import annotations

import statistics
import time
from pathlib import Path

import cantools

from drivers.protocol_v1.codec import Codec
from hil.config import load_config
from hil.offline.simulate import run_offline
from virtual_rig.plant import CranePlant, RigParams


def per_call_us(fn, n: int, repeats: int = 5) -> float:
    best = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(n):
            fn()
        best.append((time.perf_counter() - t0) / n * 1e6)
    return statistics.median(best)


def main() -> None:
    cfg = load_config()
    print("offline simulator, 15 s experiment at 1 kHz (median of 3 runs per case):")
    for case in range(1, 6):
        walls = []
        for _ in range(3):
            t0 = time.perf_counter()
            run_offline(cfg, case)
            walls.append(time.perf_counter() - t0)
        w = statistics.median(walls)
        print(f"  case {case}: {w:.3f} s  -> {cfg.trajectory.duration / w:.0f}x real time")

    plant = CranePlant(RigParams(physics_dt=0.0002), cfg.disturbances)
    us = per_call_us(lambda: plant.step(1.0, 0.0002), 20000)
    print(f"plant RK4 sub-step (physics_dt 0.2 ms): {us:.1f} us -> capacity {1e6 / us:.0f} steps/s "
          f"(real time at 5 kHz needs {us * 5000 / 1e4:.1f} % of one core)")

    db = cantools.database.load_file(str(Path(__file__).parents[1] / "drivers" / "crane.dbc"))
    tx = Codec()
    frames = [tx.encode_encoder(1000 + k, 1, k & 0xFF) for k in range(256)]
    rx = Codec()
    it = iter(range(10**9))

    def hand():
        k = next(it)
        cid, data = frames[k & 0xFF]
        rx._rx_last.clear()
        rx.decode(cid, data)

    msg = db.get_message_by_frame_id(0x120)

    def cant():
        k = next(it)
        msg.decode(frames[k & 0xFF][1])

    def hand_enc():
        tx.encode_drive_cmd(1.234, 1, 77)

    dmsg = db.get_message_by_frame_id(0x110)
    sig = {"current_cmd": 1.234, "enable": 1, "fault_reset": 0, "quick_stop": 0, "reserved": 0, "cycle": 77,
           "counter": 0, "crc": 0}

    def cant_enc():
        dmsg.encode(sig)

    h, c = per_call_us(hand, 50000), per_call_us(cant, 50000)
    he, ce = per_call_us(hand_enc, 50000), per_call_us(cant_enc, 50000)
    print(f"decode ENCODER: hand-written codec (with CRC + counter check) {h:.2f} us, cantools {c:.2f} us "
          f"(no CRC check) -> cantools/hand = {c / h:.1f}x")
    print(f"encode DRIVE_CMD: hand-written codec (with counter + CRC) {he:.2f} us, cantools {ce:.2f} us "
          f"(no CRC) -> cantools/hand = {ce / he:.1f}x")


if __name__ == "__main__":
    main()
