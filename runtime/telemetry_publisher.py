"""The Zenoh side of telemetry, in a process of its own (`python -m runtime.telemetry_publisher`).

Why a process: the Zenoh binding may hold the interpreter lock inside a call (and runs its own
threads); in the control process that could stall the cycle. Here it cannot. The parent
(runtime/telemetry.py) writes one header line (JSON: config, process name, listen endpoints, status
key), then frames `kind (1 byte) + length (uint32 LE) + body`: `R` = telemetry rows as packed
float64 (TELEMETRY_COLUMNS wide), turned into JSON batches here; `J` = `<name>\\t<json>`, where
`status` replaces the status queryable's answer and the others are published under
`<prefix>/<rig>/<name>`. This process answers `ready` or
`error <text>` on stdout once, and ends when its stdin closes (the parent ended or died), which
also withdraws its liveliness token.
"""
from __future__ import annotations

import json
import struct
import sys
from array import array

from runtime.config import TelemetryConfig
from runtime.telemetry import (MAX_ROWS_PER_MESSAGE, PUBLISHED, ROW_WIDTH, SCHEMA_VERSION, TELEMETRY_COLUMNS,
                           zenoh_config)


def _put(pub, payload) -> None:
    try:
        pub.put(payload)
    except Exception:        # a publication that fails is lost, like one Zenoh drops under congestion
        pass


def _publisher(session, cfg: TelemetryConfig, name: str):
    """zenoh-ext's advanced publisher: its cache holds the last history_s for late joiners (`hil watch`
    and the Foxglove bridge ask it: hil/commands/watch_cmd.py), sequence numbers and a heartbeat let
    subscribers detect and recover what they missed, and a liveliness token announces it. Its samples
    are plain puts: any Zenoh subscriber reads them."""
    import zenoh
    import zenoh.ext as zx
    key = cfg.key(*name.split("/"))
    if cfg.history_s <= 0:
        return session.declare_publisher(key, congestion_control=zenoh.CongestionControl.DROP)
    return zx.declare_advanced_publisher(session, key, congestion_control=zenoh.CongestionControl.DROP,
                                         cache=zx.CacheConfig(max_samples=cfg.cache_samples(name)),
                                         sample_miss_detection=zx.MissDetectionConfig(heartbeat=0.5),
                                         publisher_detection=True)


def main() -> int:
    import zenoh
    header = json.loads(sys.stdin.buffer.readline())   # binary from the start: frames follow
    cfg = TelemetryConfig(**header["cfg"])
    latest_status = [json.dumps({"process": header["process"], "state": "STARTING"}).encode()]
    try:
        session = zenoh.open(zenoh_config(cfg, header["listen"]))
        pubs = {name.encode(): _publisher(session, cfg, name) for name in PUBLISHED}
        token = session.liveliness().declare_token(cfg.key("alive", header["process"]))

        status_key = header["status_key"]

        def on_query(query):
            query.reply(status_key, latest_status[0])   # each process on its own key, even for `hil/**`

        queryable = session.declare_queryable(header["status_key"], on_query)
    except Exception as exc:
        print(f"error {type(exc).__name__}: {exc}".replace("\n", " "), flush=True)
        return 1
    print("ready", flush=True)
    inp = sys.stdin.buffer
    tele = pubs[b"telemetry"]
    anchor: dict = {}                            # {"t0": cycle 0 on the wall clock}, once the run has it
    while True:
        head = inp.read(5)
        if len(head) < 5:
            break                                # the parent closed the pipe (or died)
        kind, size = head[:1], struct.unpack("<I", head[1:])[0]
        body = inp.read(size)
        if len(body) < size:
            break
        if kind == b"R":                         # rows of packed doubles -> JSON batches
            flat = array("d")
            flat.frombytes(body)
            rows = [[int(flat[i]), *flat[i + 1:i + ROW_WIDTH - 1], bool(flat[i + ROW_WIDTH - 1])]
                    for i in range(0, len(flat), ROW_WIDTH)]
            for j in range(0, len(rows), MAX_ROWS_PER_MESSAGE):
                _put(tele, json.dumps({"v": SCHEMA_VERSION, "run": header["run"], **anchor, "columns": TELEMETRY_COLUMNS,
                                       "rows": rows[j:j + MAX_ROWS_PER_MESSAGE]}))
            continue
        name, _, payload = body.partition(b"\t")
        if name == b"status":
            latest_status[0] = payload
        elif name == b"anchor":
            anchor["t0"] = json.loads(payload)
        elif name in pubs:
            _put(pubs[name], payload)
    queryable.undeclare()
    token.undeclare()
    session.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
