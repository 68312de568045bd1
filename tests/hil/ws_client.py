"""A Foxglove WebSocket client written from the protocol's specification (foxglove/ws-protocol,
docs/spec.md: serverInfo/advertise/subscribe in text frames, MessageData = 0x01 + subscription id
u32 + log time u64 + payload in binary frames) on a plain socket: independent of foxglove-sdk,
whose server it checks (tests/hil/test_watch.py)."""
from __future__ import annotations

import base64
import json
import os
import socket
import struct


class WsClient:
    def __init__(self, port: int, subprotocol: str, timeout: float = 5.0):
        self.sock = socket.create_connection(("127.0.0.1", port), timeout=timeout)
        key = base64.b64encode(os.urandom(16)).decode()
        self.sock.sendall((f"GET / HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
                           f"Sec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n"
                           f"Sec-WebSocket-Protocol: {subprotocol}\r\n\r\n").encode())
        head = b""
        while b"\r\n\r\n" not in head:
            chunk = self.sock.recv(4096)
            if not chunk:
                break
            head += chunk
        head, _, self._buf = head.partition(b"\r\n\r\n")
        lines = head.decode(errors="replace").split("\r\n")
        self.status = int(lines[0].split()[1]) if lines and len(lines[0].split()) > 1 else 0
        self.headers = {k.strip().lower(): v.strip() for k, _, v in (x.partition(":") for x in lines[1:])}

    def _read(self, n: int) -> bytes:
        while len(self._buf) < n:
            chunk = self.sock.recv(65536)
            if not chunk:
                raise ConnectionError("server closed the connection")
            self._buf += chunk
        out, self._buf = self._buf[:n], self._buf[n:]
        return out

    def frame(self) -> tuple[int, bytes]:
        """(opcode, payload) of the next whole message (the server's frames are unmasked)."""
        b0, b1 = self._read(2)
        n = b1 & 0x7F
        if n == 126:
            n = struct.unpack(">H", self._read(2))[0]
        elif n == 127:
            n = struct.unpack(">Q", self._read(8))[0]
        mask = self._read(4) if b1 & 0x80 else None
        data = self._read(n)
        if mask:
            data = bytes(c ^ mask[i % 4] for i, c in enumerate(data))
        return b0 & 0x0F, data

    def send_json(self, obj) -> None:
        data, mask = json.dumps(obj).encode(), os.urandom(4)       # a client masks every frame (RFC 6455)
        n = len(data)
        head = bytes([0x81]) + (bytes([0x80 | n]) if n < 126 else bytes([0x80 | 126]) + struct.pack(">H", n))
        self.sock.sendall(head + mask + bytes(c ^ mask[i % 4] for i, c in enumerate(data)))

    @staticmethod
    def message_data(payload: bytes) -> tuple[int, int, bytes]:
        """(subscription id, log time [ns], message) of a binary MessageData (opcode 0x01)."""
        assert payload[0] == 0x01, payload[:1]
        sub, t = struct.unpack_from("<IQ", payload, 1)
        return sub, t, payload[13:]

    def close(self) -> None:
        self.sock.close()
