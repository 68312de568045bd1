"""A run folder as one MCAP file, for Foxglove and PlotJuggler (`hil export RUN_DIR --mcap`).

Channels (JSON messages, each with a JSON Schema whose properties carry their unit):
  /crane/row      one message per control cycle: timeseries.csv's columns (runtime/row.py)
  /crane/timing   one per cycle: timing.csv (wake-up jitter, compute time, command->answer latency)
  /crane/event    the run's events (state changes, faults, the stop) from result.json
  /can/raw        every frame of the bus recording: id, extended, direction, dlc, data (hex)
  /can/<MESSAGE>  frames decoded with drivers/crane.dbc (and the run's [device.dbc] file)
Metadata records: "config" (config.toml), "run_info" (versions, revision, host), "result".
Log times are wall-clock nanoseconds: rows at result.json's wall_clock_cycle0 + time, frames at
their recorded timestamps (both UTC), so rows and frames line up in Foxglove's timeline.
"""
from __future__ import annotations

import datetime
import json
from pathlib import Path

import can
import numpy as np

from controller.errors import ConfigError
from hil.offline.report import read_csv
from runtime.row import COLUMNS, TIMING_UNITS, row_schema

CRANE_DBC = Path(__file__).resolve().parents[2] / "drivers" / "crane.dbc"


def _schema(title: str, props: dict[str, tuple[str, str]], kind="number") -> bytes:
    return json.dumps({"title": title, "type": "object", "properties": {
        k: {"type": kind if k != "cycle" else "integer", "unit": u, "description": f"{d} [{u}]"}
        for k, (u, d) in props.items()}}).encode()


def _ns(t: float) -> int:
    return int(round(t * 1e9))


def _finite(v: float):
    return None if v != v else v           # JSON has no NaN: null


def export_mcap(run_dir: Path, out: Path | None = None) -> tuple[Path, dict]:
    """Write RUN_DIR/run.mcap (or `out`); returns the path and the message counts per topic."""
    from mcap.writer import Writer
    from hil.config import load_config
    run_dir = Path(run_dir)
    for name in ("timeseries.csv", "config.toml"):
        if not (run_dir / name).is_file():
            raise ConfigError(f"{run_dir}: not a run folder (no {name})")
    result = json.loads((run_dir / "result.json").read_text()) if (run_dir / "result.json").is_file() else {}
    info = json.loads((run_dir / "run_info.json").read_text()) if (run_dir / "run_info.json").is_file() else {}
    exp = load_config(run_dir / "config.toml")
    rows = read_csv(run_dir / "timeseries.csv")
    timing = read_csv(run_dir / "timing.csv") if (run_dir / "timing.csv").is_file() else {}
    log_name = result.get("bus_log", {}).get("file", exp.recording.bus_log)
    log_path = run_dir / log_name
    anchor = result.get("wall_clock_cycle0")
    t0 = datetime.datetime.fromisoformat(anchor).timestamp() if anchor else 0.0
    dbs = _databases(exp)
    out = Path(out) if out else run_dir / "run.mcap"
    counts: dict[str, int] = {}
    with open(out, "wb") as f:
        w = Writer(f)
        w.start(profile="", library="crane-hil")

        def channel(topic, schema_name, schema):
            sid = w.register_schema(name=schema_name, encoding="jsonschema", data=schema)
            return w.register_channel(topic=topic, message_encoding="json", schema_id=sid)

        def put(ch, topic, t, msg):
            w.add_message(channel_id=ch, log_time=_ns(t), publish_time=_ns(t), data=json.dumps(msg).encode(),
                          sequence=counts.get(topic, 0))
            counts[topic] = counts.get(topic, 0) + 1

        ch_row = channel("/crane/row", "crane_hil.Row", json.dumps(row_schema()).encode())
        n = len(rows["time"])
        cols = [rows[c] for c in COLUMNS]
        for k in range(n):
            msg = {"cycle": k, **{c: _finite(float(v[k])) for c, v in zip(COLUMNS, cols)}}
            put(ch_row, "/crane/row", t0 + float(rows["time"][k]), msg)
        if timing:
            ch_t = channel("/crane/timing", "crane_hil.Timing", _schema("cycle timing", TIMING_UNITS))
            tcols = {c: timing[c] for c in TIMING_UNITS if c in timing}
            for k in range(len(timing["cycle"])):
                cyc = int(timing["cycle"][k])
                msg = {c: (int(v[k]) if c == "cycle" else _finite(float(v[k]))) for c, v in tcols.items()}
                put(ch_t, "/crane/timing", t0 + cyc * exp.dt, msg)
        events = result.get("events", [])
        if events:
            ch_e = channel("/crane/event", "crane_hil.Event", json.dumps({
                "title": "run event", "type": "object", "properties": {
                    "t": {"type": "number", "unit": "s", "description": "since the controller started [s]"},
                    "kind": {"type": "string"}, "text": {"type": "string"}}}).encode())
            start = datetime.datetime.fromisoformat(info["wall_clock_start"]).timestamp() if info else t0
            for e in events:
                put(ch_e, "/crane/event", start + float(e["t"]), e)
        if log_path.is_file():
            _frames(w, channel, put, log_path, dbs)
        w.add_metadata("config", {"toml": (run_dir / "config.toml").read_text()})
        if info:
            w.add_metadata("run_info", {k: json.dumps(v) for k, v in info.items()})
        if result:
            w.add_metadata("result", {k: json.dumps(v) for k, v in result.items() if k not in ("events", "run_info")})
        w.finish()
    return out, counts


def _databases(exp) -> list:
    import cantools
    dbs = [cantools.database.load_file(str(CRANE_DBC))]
    if exp.device.dbc.file:
        try:
            dbs.append(cantools.database.load_file(exp.device.dbc.file))
        except (OSError, ValueError) as exc:
            raise ConfigError(f"device.dbc.file = {exp.device.dbc.file!r}: cannot be loaded ({exc})") from None
    return dbs


def _frames(w, channel, put, log_path: Path, dbs) -> None:
    raw = channel("/can/raw", "crane_hil.CanFrame", json.dumps({
        "title": "CAN frame", "type": "object", "properties": {
            "id": {"type": "integer", "description": "arbitration id"}, "extended": {"type": "boolean"},
            "rx": {"type": "boolean", "description": "received (false: sent by the controller)"},
            "dlc": {"type": "integer", "unit": "bytes"}, "data": {"type": "string", "description": "hex"}}}).encode())
    decoded: dict[int, tuple] = {}
    for db in dbs:
        for m in db.messages:
            if m.frame_id in decoded:
                continue
            props = {s.name: (s.unit or "-", (s.comment or s.name).split(".")[0]) for s in m.signals}
            decoded[m.frame_id] = (m, channel(f"/can/{m.name}", f"crane_hil.{m.name}", _schema(m.name, props)),
                                   f"/can/{m.name}")
    for msg in can.LogReader(str(log_path)):
        if msg.is_error_frame:
            continue
        t = msg.timestamp
        put(raw, "/can/raw", t, {"id": msg.arbitration_id, "extended": msg.is_extended_id, "rx": bool(msg.is_rx),
                                 "dlc": msg.dlc, "data": bytes(msg.data).hex()})
        hit = decoded.get(msg.arbitration_id)
        if hit is None or hit[0].is_extended_frame != msg.is_extended_id:
            continue
        m, ch, topic = hit
        try:
            vals = m.decode(bytes(msg.data), decode_choices=False)
        except Exception:          # a frame its DBC cannot decode stays in /can/raw only
            continue
        put(ch, topic, t, {k: (float(v) if not isinstance(v, (int, np.integer)) else int(v)) for k, v in vals.items()})
