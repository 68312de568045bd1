"""The host-local buses compared in one run: round trip of a two-process python-can ping-pong on
crane_local (the default) and on udp_multicast (hop limit 0), alternating, three rounds each.

    ../shared/tools/netns-run .venv/bin/python benchmarks/bench_bus.py

Prints one JSON line per round and the medians with the ratio crane_local / udp_multicast.
"""
from __future__ import annotations

import json
import os
import statistics

from hil.offline.bench import ping_pong

BUSES = {
    "crane_local": {"interface": "crane_local", "channel": f"bench{os.getpid()}"},
    "udp_multicast": {"interface": "udp_multicast", "channel": "239.74.163.2", "port": 43990, "hop_limit": 0},
}


def main(rounds: int = 3, n: int = 5000) -> dict:
    got: dict[str, list[dict]] = {k: [] for k in BUSES}
    for r in range(rounds):
        for name, kw in BUSES.items():
            res = ping_pong(kw, n)["rtt_us"]
            got[name].append(res)
            print(json.dumps({"round": r, "bus": name, **res}), flush=True)
    med = {name: {q: statistics.median(x[q] for x in rs) for q in rs[0]} for name, rs in got.items()}
    ratio = {q: round(med["crane_local"][q] / med["udp_multicast"][q], 2) for q in med["crane_local"]}
    summary = {"median_of_rounds_us": med, "ratio_crane_local_to_udp_multicast": ratio}
    print(json.dumps(summary, indent=1))
    return summary


if __name__ == "__main__":
    main()
