"""`hil watch`: the live subscription view of a running rig (docs/telemetry.md).

`WatchState` folds the messages into the latest state, rates and events and renders a text view;
the command refreshes it a few times a second (plain ANSI, no extra package), or with --raw
prints one JSON line per message for piping.
"""
from __future__ import annotations

import collections
import json
import math
import time

from runtime.telemetry import invalid_sample


def sample_kind(key: str) -> str:
    """What a telemetry key carries: its last chunk (`rig/state` for the rig's)."""
    return "rig/state" if key.endswith("/rig/state") else key.rsplit("/", 1)[-1]


class Feed:
    """Telemetry samples in as Zenoh delivers them, out in order and once each (`emit(key, payload)`).

    A viewer that joins a run late, or is connected only after the run began, asks the publishers'
    caches for the run's history (hil/commands/watch_cmd.py). That history can arrive after the live
    samples that followed it, and repeats some of them. So each run's rows go out in cycle order and
    its events in `seq` order; a gap is held for `hold_s` (its history may still come), then counted
    in `missed` and passed; duplicates are dropped. `put()` returns True when a run was first seen
    past its start, i.e. when the caller should fetch the history."""

    def __init__(self, emit, hold_s: float = 2.0, remember: int = 100_000):
        self.emit, self.hold_s = emit, hold_s
        self._next: dict[tuple, int] = {}          # (kind, run, process) -> next sequence number due
        self._held: dict[tuple, list] = {}         # ... -> [(seq, n, key, payload, arrival)] out of order
        self._seen: set = set()
        self._seen_order: collections.deque = collections.deque()
        self._remember = remember
        self.missed = 0                            # rows and events that never came
        self.duplicates = 0
        self.joined_at: dict[str, int] = {}        # run -> first cycle seen, where that was not 0

    @staticmethod
    def _sequence(kind: str, payload) -> tuple | None:
        """(stream, first sequence number, count) of an ordered message, else None."""
        if not isinstance(payload, dict) or invalid_sample(kind, payload) is not None:
            return None
        if kind == "telemetry":
            rows = payload["rows"]
            return ("telemetry", payload.get("run"), None), rows[0][0], len(rows)
        if kind == "events" and isinstance(payload.get("seq"), int):
            return ("events", payload.get("run"), payload.get("process")), payload["seq"], 1
        return None

    def put(self, key: str, payload, raw: bytes, now: float) -> bool:
        digest = hash((key, raw))
        if digest in self._seen:
            self.duplicates += 1
            return False
        self._seen.add(digest)
        self._seen_order.append(digest)
        if len(self._seen_order) > self._remember:
            self._seen.discard(self._seen_order.popleft())
        seq = self._sequence(sample_kind(key), payload)
        if seq is None:
            self.emit(key, payload)
            return False
        stream, first, n = seq
        late_start = stream not in self._next and first > 0
        due = self._next.setdefault(stream, 0)
        if first + n <= due:                       # all of it came already
            self.duplicates += 1
            return False
        if first > due:
            self._held.setdefault(stream, []).append((first, n, key, payload, now))
            self._held[stream].sort(key=lambda h: h[0])
            return late_start
        self._out(stream, key, payload, first, n, due)
        self._drain(stream)
        return late_start

    def _out(self, stream, key, payload, first, n, due) -> None:
        if first < due and stream[0] == "telemetry":          # overlaps what went out: the new rows only
            payload = {**payload, "rows": payload["rows"][due - first:]}
        self.emit(key, payload)
        self._next[stream] = first + n

    def _drain(self, stream, now: float | None = None) -> None:
        held = self._held.get(stream, [])
        while held:
            first, n, key, payload, t = held[0]
            due = self._next[stream]
            if first + n <= due:
                held.pop(0)
                self.duplicates += 1
            elif first <= due:
                held.pop(0)
                self._out(stream, key, payload, first, n, due)
            elif now is not None and now - t >= self.hold_s:   # waited long enough: that part never comes
                held.pop(0)
                if stream[0] == "telemetry" and due == 0:
                    self.joined_at[str(stream[1])] = first
                else:
                    self.missed += first - due
                self._out(stream, key, payload, first, n, first)
            else:
                break

    def flush(self, now: float) -> None:
        """Pass the gaps held longer than hold_s (call a few times a second)."""
        for stream in list(self._held):
            self._drain(stream, now)

    def summary(self) -> str:
        joined = ", ".join(f"run {r} at cycle {c}" for r, c in self.joined_at.items())
        return (f"{self.missed} missed, {self.duplicates} duplicates dropped"
                + (f"; joined {joined} (before that: older than the publishers' history)" if joined else ""))


class WatchState:
    def __init__(self, window_s: float = 2.0):
        self.alive: dict[str, bool] = {}
        self.latest_row: dict | None = None
        self.latest_timing: dict[str, dict] = {}
        self.rig_state: dict | None = None
        self.events: collections.deque = collections.deque(maxlen=10)
        self.status: dict[str, dict] = {}
        self.messages = 0
        self.malformed = 0                 # messages on the key that are not ours: counted, dropped
        self.last_malformed: str | None = None
        self.rows = 0
        self.row_runs: dict[str, float] = {}   # run id of the rows -> when last seen: two at once, two publishers
        self.gaps = 0                      # telemetry cycles missing between messages since joining
        self.first_cycle: int | None = None   # the first cycle this watcher saw (joined late: > 0)
        self._last_cycle: int | None = None
        self._window = window_s
        self._arrivals: collections.deque = collections.deque()   # (time, rows)

    def on_liveliness(self, key: str, alive: bool) -> None:
        self.alive[key.rsplit("/", 1)[-1]] = alive

    def on_sample(self, key: str, payload: dict, now: float | None = None) -> None:
        now = time.monotonic() if now is None else now
        kind = sample_kind(key)
        why = invalid_sample(kind, payload)
        if why is not None:
            self.malformed += 1
            self.last_malformed = f"{key}: {why}"
            return
        self.messages += 1
        if kind == "rig/state":
            self.rig_state = payload
        elif kind == "telemetry":
            cols, rows = payload["columns"], payload["rows"]
            self.row_runs[str(payload.get("run"))] = now
            if rows:
                first = rows[0][0]
                if self._last_cycle is not None and first > self._last_cycle + 1:
                    self.gaps += first - self._last_cycle - 1
                if self.first_cycle is None or (self._last_cycle is not None and first == 0):
                    self.gaps, self.first_cycle = 0, first   # joined, or a new run
                self._last_cycle = rows[-1][0]
                self.latest_row = dict(zip(cols, rows[-1]))
                self.rows += len(rows)
                self._arrivals.append((now, len(rows)))
        elif kind == "timing":
            self.latest_timing[payload.get("process", "?")] = payload
        elif kind == "events":
            self.events.append(payload)
        elif kind == "status":
            self.status[payload.get("process", "?")] = payload

    def row_rate(self, now: float | None = None) -> float:
        now = time.monotonic() if now is None else now
        while self._arrivals and self._arrivals[0][0] < now - self._window:
            self._arrivals.popleft()
        return sum(n for _, n in self._arrivals) / self._window

    def render(self, now: float | None = None) -> str:
        out = []
        procs = "  ".join(f"{p}: {'up' if a else 'gone'}" for p, a in sorted(self.alive.items())) or "none seen yet"
        out.append(f"processes  {procs}")
        joined = f" (joined at cycle {self.first_cycle})" if self.first_cycle else ""
        out.append(f"telemetry  {self.row_rate(now):7.1f} cycles/s   {self.rows} cycles, {self.messages} messages, "
                   f"{self.gaps} cycles missed{joined}")
        recent = sorted(r for r, t in self.row_runs.items() if t >= (time.monotonic() if now is None else now) - self._window)
        if len(recent) > 1:
            out.append(f"WARNING    {len(recent)} publishers of rows on the key (runs {', '.join(recent)}): an impostor, "
                       "or two rigs with one name")
        if self.malformed:
            out.append(f"DROPPED    {self.malformed} malformed messages on the key (last: {self.last_malformed})")
        r = self.latest_row
        if r:
            out.append(f"cycle {r['cycle']:>6}  t = {r['time']:7.3f} s   state {self._state()}")
            out.append(f"  trolley_position {r['trolley_position']:8.4f} m   (cmd {r['trolley_position_cmd']:8.4f})"
                       f"   position_error {r['position_error']:+.5f} m")
            out.append(f"  sway_angle       {math.degrees(r['sway_angle']):+8.3f} deg "
                       f"(ref {math.degrees(r['sway_angle_cmd']):+.3f})"
                       f"   sliding {r['sliding']:+.4f}")
            out.append(f"  current_cmd      {r['current_cmd']:+8.3f} A{'  SATURATED' if r['saturated'] else ''}"
                       f"   disturbance_estimate {r['disturbance_estimate']:+.3f}")
        for proc, t in sorted(self.latest_timing.items()):
            j = t.get("wake_jitter_us", {})
            out.append(f"timing [{proc}]  jitter median/p99/max {j.get('median')}/{j.get('p99')}/{j.get('max')} us"
                       f"   overruns {t.get('overruns_total')}   rejected {t.get('frames_rejected_total')}")
        s = self.rig_state
        if s:
            out.append(f"rig        t = {s['t']:7.3f} s  x = {s['trolley_position']:.4f} m  sway = "
                       f"{math.degrees(s['sway_angle']):+.3f} deg  drive {s['drive_state']}  fault {s['fault_code']}")
        out.append("events")
        for e in list(self.events)[-6:]:
            out.append(f"  [{e.get('process')}] {e.get('kind')}: {e.get('text')}")
        return "\n".join(out)

    def _state(self) -> str:
        for e in reversed(self.events):
            if e.get("process") == "control" and e.get("kind") == "state":
                return e["text"]
        return self.status.get("control", {}).get("state", "?")   # joined late: what the queryable said


def raw_line(key: str, payload=None, liveliness: str | None = None) -> str:
    """One JSON line per message, as received (a debugging tap): a message that is not ours says why."""
    rec = {"key": key, "t_recv": time.time()}
    if liveliness is not None:
        rec["liveliness"] = liveliness
    else:
        rec["payload"] = payload
        why = invalid_sample(sample_kind(key), payload)
        if why is not None:
            rec["malformed"] = why
    return json.dumps(rec)



def flat_lines(payload: dict) -> list[str]:
    """One flat JSON object per control cycle of a `telemetry` message: {"timestamp": experiment time [s],
    "cycle", and every column by name} (PlotJuggler's JSON streamers take it as it is). A message
    that is not a valid telemetry batch gives none."""
    if invalid_sample("telemetry", payload) is not None:
        return []
    cols = payload.get("columns") or []
    out = []
    for row in payload.get("rows") or []:
        rec = dict(zip(cols, row))
        rec["timestamp"] = rec.get("time")
        out.append(json.dumps(rec))
    return out
