"""The Zenoh side of telemetry, in a process of its own (`python -m hil.telemetry_publisher`).

Why a process: the Zenoh binding may hold the interpreter lock inside a call (and runs its own
threads); in the control process that could stall the cycle. Here it cannot. The parent
(hil/telemetry.py) writes one header line (JSON: config, process name, listen endpoints, status
key), then lines `<name>\\t<json>`; `status` lines replace the answer of the status queryable, the
others are published under `<prefix>/<rig>/<name>`. This process answers `ready` or
`error <text>` on stdout once, and ends when its stdin closes (the parent ended or died), which
also withdraws its liveliness token.
"""
from __future__ import annotations

import json
import sys

from hil.config import TelemetryConfig
from hil.telemetry import PUBLISHED, zenoh_config


def main() -> int:
    import zenoh
    header = json.loads(sys.stdin.readline())
    cfg = TelemetryConfig(**header["cfg"])
    latest_status = [b"{}"]
    try:
        session = zenoh.open(zenoh_config(cfg, header["listen"]))
        pubs = {name.encode(): session.declare_publisher(cfg.key(*name.split("/")),
                                                         congestion_control=zenoh.CongestionControl.DROP)
                for name in PUBLISHED}
        token = session.liveliness().declare_token(cfg.key("alive", header["process"]))

        def on_query(query):
            query.reply(query.key_expr, latest_status[0])

        queryable = session.declare_queryable(header["status_key"], on_query)
    except Exception as exc:
        print(f"error {type(exc).__name__}: {exc}".replace("\n", " "), flush=True)
        return 1
    print("ready", flush=True)
    dropped = 0
    for line in sys.stdin.buffer:
        name, _, payload = line.rstrip(b"\n").partition(b"\t")
        if name == b"status":
            latest_status[0] = payload
            continue
        pub = pubs.get(name)
        if pub is None:
            dropped += 1
            continue
        try:
            pub.put(payload)
        except Exception:
            dropped += 1
    queryable.undeclare()
    token.undeclare()
    session.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
