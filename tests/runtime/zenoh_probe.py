"""A plain zenoh subscriber (not the project's helper), as any user would write one from docs/telemetry.md.

    python zenoh_probe.py --connect tcp/127.0.0.1:7447 [--listen ENDPOINTS] --key 'hil/**' --out probe.jsonl
                          [--query hil/crane1/status]

Writes one JSON line per sample, liveliness change and status reply; prints "ready" once declared.
Stops on SIGTERM, flushing what it has.
"""
import argparse
import json
import signal
import threading

import zenoh

ap = argparse.ArgumentParser()
ap.add_argument("--connect", default="")
ap.add_argument("--listen", default="")
ap.add_argument("--key", default="hil/**")
ap.add_argument("--out", required=True)
ap.add_argument("--query", default=None)
args = ap.parse_args()

conf = zenoh.Config()
conf.insert_json5("mode", '"peer"')
conf.insert_json5("scouting/multicast/enabled", "false")
conf.insert_json5("connect/endpoints", json.dumps([e for e in args.connect.split(",") if e]))
conf.insert_json5("listen/endpoints", json.dumps([e for e in args.listen.split(",") if e]))
conf.insert_json5("connect/retry", '{"period_init_ms": 200, "period_max_ms": 1000}')
lock = threading.Lock()
out = open(args.out, "w")


def write(rec):
    with lock:
        out.write(json.dumps(rec) + "\n")
        out.flush()


def on_sample(s):
    write({"type": "sample", "key": str(s.key_expr), "payload": json.loads(s.payload.to_bytes())})


def on_live(s):
    write({"type": "liveliness", "key": str(s.key_expr), "kind": str(s.kind)})


stop = threading.Event()
signal.signal(signal.SIGTERM, lambda *a: stop.set())
session = zenoh.open(conf)
sub = session.declare_subscriber(args.key, on_sample)
live = session.liveliness().declare_subscriber(args.key, on_live, history=True)
print("ready", flush=True)
while not stop.wait(0.2):
    if args.query:
        for r in session.get(args.query, timeout=1.0):
            if r.ok is not None:
                write({"type": "reply", "key": str(r.ok.key_expr), "payload": json.loads(r.ok.payload.to_bytes())})
session.close()
with lock:
    out.close()
