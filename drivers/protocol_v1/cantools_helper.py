"""Build valid protocol v1 frames with cantools: it encodes the signals, this fills the counter and CRC.

    import cantools
    from drivers.protocol_v1.cantools_helper import CRANE_DBC, Sealer

    db = cantools.database.load_file(CRANE_DBC)
    seal = Sealer()                                        # one rolling counter per identifier
    data = seal.encode(db.get_message_by_name("DRIVE_CMD"),
                       {"current_cmd": 1.5, "enable": 1, "fault_reset": 0, "quick_stop": 0,
                        "reserved": 0, "cycle": 0})
    bus.send(can.Message(arbitration_id=0x110, data=data, is_extended_id=False))

The counter goes up by one per frame and identifier (a repeat, or a jump of more than 100, is
rejected; docs/protocol.md), the CRC is CRC-8/SAE-J1850 over the identifier (2 bytes,
little-endian) then bytes 0..6, as drivers/crane.dbc's signal comments say.
"""
from __future__ import annotations

from pathlib import Path

from drivers.protocol_v1.codec import frame_crc

CRANE_DBC = str(Path(__file__).resolve().parents[1] / "crane.dbc")


def seal(frame_id: int, data: bytes, counter: int) -> bytes:
    """`data` (8 bytes) with byte 6 = counter and byte 7 = its CRC."""
    head = bytes(data[:6]) + bytes((counter & 0xFF,))
    return head + bytes((frame_crc(frame_id, head),))


class Sealer:
    """Encodes a cantools message with the next counter of its identifier and a valid CRC."""

    def __init__(self, start: int = 0):
        self._next: dict[int, int] = {}
        self._start = start & 0xFF

    def encode(self, message, signals: dict) -> bytes:
        n = self._next.get(message.frame_id, self._start)
        self._next[message.frame_id] = (n + 1) & 0xFF
        data = message.encode({**signals, "counter": n, "crc": 0})
        return seal(message.frame_id, data, n)
