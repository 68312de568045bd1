"""A run folder as one MCAP file, for Foxglove and PlotJuggler (`hil export RUN_DIR --mcap`).

Channels (JSON messages, each with a JSON Schema whose properties carry their unit):
  /crane/row      one message per control cycle: timeseries.csv's columns (runtime/row.py)
  /crane/timing   one per cycle: timing.csv (wake-up jitter, compute time, command->answer latency)
  /crane/event    the run's events (state changes, faults, the stop) from result.json
  /can/raw        every frame of the bus recording: id, extended, direction, dlc, data (hex)
  /can/<MESSAGE>  frames decoded with drivers/crane.dbc (and the run's [device.dbc] file)
  /canopen/...    a CiA 402 drive's frames decoded: RPDO1/TPDO1 by the mapping in force, named from
                  its EDS; heartbeats, EMCY, SYNC, NMT
Metadata records: "config" (config.toml), "run_info" (versions, revision, host), "result".
One timeline (`Timeline`), in wall-clock nanoseconds (UTC): rows and timing at the run's anchor +
the row's time; frames and events at their own wall-clock time in real time, and in lockstep (where
a cycle takes less wall time than its period) at the time of the cycle they happened in, found from
timing.csv's wall_clock column. The anchor is result.json's wall_clock_cycle0, or for a killed run
(no result.json) cycle 0's wake-up in timing.csv less its lateness.
"""
from __future__ import annotations

import datetime
import json
from pathlib import Path

import numpy as np

from controller.errors import ConfigError
from hil.offline.report import read_csv
from runtime.recording import read_bus_log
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
    line = Timeline.of_run(result, info, rows, timing, exp.dt)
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
            put(ch_row, "/crane/row", line.of_cycle(k), msg)
        if timing:
            ch_t = channel("/crane/timing", "crane_hil.Timing", _schema("cycle timing", TIMING_UNITS))
            tcols = {c: timing[c] for c in TIMING_UNITS if c in timing}
            for k in range(len(timing["cycle"])):
                cyc = int(timing["cycle"][k])
                msg = {c: (int(v[k]) if c == "cycle" else _finite(float(v[k]))) for c, v in tcols.items()}
                put(ch_t, "/crane/timing", line.of_cycle(cyc), msg)
        events = result.get("events", [])
        if events:
            ch_e = channel("/crane/event", "crane_hil.Event", json.dumps({
                "title": "run event", "type": "object", "properties": {
                    "t": {"type": "number", "unit": "s", "description": "since the controller started [s]"},
                    "kind": {"type": "string"}, "text": {"type": "string"}}}).encode())
            t_events = _unix(result.get("wall_clock_events_t0") or info.get("wall_clock_start"))
            for e in events:
                put(ch_e, "/crane/event", line.of_wall(t_events + float(e["t"])), e)
        if log_path.is_file():
            _frames(w, channel, put, log_path, dbs, line, _canopen_decoders(exp, result))
        w.add_metadata("config", {"toml": (run_dir / "config.toml").read_text()})
        if info:
            w.add_metadata("run_info", {k: json.dumps(v) for k, v in info.items()})
        if result:
            w.add_metadata("result", {k: json.dumps(v) for k, v in result.items() if k not in ("events", "run_info")})
        w.finish()
    return out, counts


def _unix(iso: str | None) -> float:
    return datetime.datetime.fromisoformat(iso).timestamp() if iso else 0.0


class Timeline:
    """The export's one clock: a cycle's time and a wall-clock time [UNIX s] -> log time [UNIX s]."""

    def __init__(self, anchor: float, row_time, wall=None, lockstep: bool = False):
        self.anchor, self.row_time = anchor, np.asarray(row_time, dtype=float)
        self.wall = None
        if lockstep and wall is not None and len(wall) and np.isfinite(wall).all():
            self.wall = np.asarray(wall, dtype=float)
            # the last cycle ends a typical cycle's wall time after it began
            self.last_end = self.wall[-1] + (float(np.median(np.diff(self.wall))) if len(self.wall) > 1 else 0.0)

    @classmethod
    def of_run(cls, result: dict, info: dict, rows: dict, timing: dict, period: float) -> "Timeline":
        n = len(rows["time"])
        wall = timing.get("wall_clock")           # absent in recordings made before it was recorded
        wall = None if wall is None else np.asarray(wall[:n], dtype=float)
        lockstep = bool(info.get("lockstep", False))
        if result.get("wall_clock_cycle0"):
            anchor = _unix(result["wall_clock_cycle0"])
        elif wall is not None and len(wall) and np.isfinite(wall[0]):    # a killed run
            late = 0.0 if lockstep else float(np.nan_to_num(timing["wake_jitter_us"][0])) * 1e-6
            anchor = float(wall[0]) - late
        else:
            anchor = _unix(info.get("wall_clock_start"))
        return cls(anchor, rows["time"], wall, lockstep)

    def of_cycle(self, k: int) -> float:
        return self.anchor + float(self.row_time[k])

    def of_wall(self, t: float) -> float:
        if self.wall is None:                     # real time: the wall clock is the run's clock
            return t
        w, last = self.wall, len(self.wall) - 1
        k = int(np.searchsorted(w, t, side="right")) - 1
        if k < 0:                                 # before cycle 0: as far before it as on the wall clock
            return self.anchor + float(self.row_time[0]) - (w[0] - t)
        if k == last and t >= self.last_end:      # after the last cycle: at the wall clock's pace
            return self.of_cycle(last) + (t - w[last])
        return self.of_cycle(k)


def _databases(exp) -> list:
    import cantools
    dbs = [cantools.database.load_file(str(CRANE_DBC))]
    if exp.device.dbc.file:
        try:
            dbs.append(cantools.database.load_file(exp.device.dbc.file))
        except (OSError, ValueError) as exc:
            raise ConfigError(f"device.dbc.file = {exp.device.dbc.file!r}: cannot be loaded ({exc})") from None
    return dbs


# units of the CiA 402 objects the backend maps (drivers/cia402/device.py), for the schemas
_CIA402_UNITS = {0x6040: "-", 0x6041: "-", 0x6064: "inc", 0x6071: "per mille of 0x6076", 0x6077: "per mille of 0x6076",
                 0x6078: "per mille of 0x6075", 0x6072: "per mille of 0x6076"}
_NMT_STATES = {0: "BOOTUP", 4: "STOPPED", 5: "OPERATIONAL", 127: "PRE-OPERATIONAL"}


def _canopen_decoders(exp, result: dict) -> dict[int, tuple[str, dict, object]]:
    """CAN id -> (topic, schema properties, decode(data) -> dict) for a CiA 402 drive's frames: RPDO1 and
    TPDO1 by the mapping the drive had in force (result.json devices.cia402.mapping, read back at
    start-up), named from its EDS; heartbeats (the drive's and the controller's), EMCY, SYNC, NMT."""
    import struct
    if exp.device.drive != "cia402":
        return {}
    import canopen
    from drivers.cia402.device import _INT, eds_path     # the backend's own CiA 301 type -> struct table
    c = exp.device.cia402
    n = c.node_id
    try:
        od = canopen.import_od(str(eds_path(c)), n)
    except Exception:                         # the EDS is not on this machine: objects by number
        od = None
    out: dict[int, tuple[str, dict, object]] = {}
    mapping = (result.get("devices", {}).get("cia402") or {}).get("mapping") or {}
    for pdo, cob, canopen_name in (("RPDO1", 0x200 + n, "RxPDO1"), ("TPDO1", 0x180 + n, "TxPDO1")):
        fields, fmt = [], "<"
        entries = next((v for k, v in mapping.items() if k.split("_")[0] in (pdo, canopen_name)), [])
        for entry in entries:                          # "0x6041:0/16"
            idx, rest = entry.split(":")
            idx, sub, bits = int(idx, 16), *map(int, rest.split("/"))
            try:
                var = od.get_variable(idx, sub) if od is not None else None
            except (KeyError, AttributeError):
                var = None
            ch = _INT.get(var.data_type) if var is not None else None
            fmt += ch if ch and struct.calcsize(ch) * 8 == bits else {8: "B", 16: "H", 32: "I"}.get(bits, f"{bits // 8}s")
            fields.append(((var.name if var is not None else f"0x{idx:04X}") + f" 0x{idx:04X}", _CIA402_UNITS.get(idx, "-")))
        if fields:
            st = struct.Struct(fmt)
            names = [f for f, _ in fields]

            def dec(data, st=st, names=names):
                vals = st.unpack(bytes(data[:st.size]))
                return {k: (v if isinstance(v, int) else v.hex()) for k, v in zip(names, vals)}
            out[cob] = (f"/canopen/{pdo}", {f: (u, f) for f, u in fields}, dec)

    def heartbeat(data):
        state = data[0] & 0x7F if data else None
        return {"state": state, "state_name": _NMT_STATES.get(state, "unknown")}
    for node, what in ((n, "drive"), (c.master_node_id, "controller")):
        out[0x700 + node] = (f"/canopen/heartbeat_{what}", {"state": ("-", "NMT state")}, heartbeat)
    out[0x80 + n] = ("/canopen/EMCY", {"error_code": ("-", "error code"), "error_register": ("-", "error register")},
                     lambda d: {"error_code": int.from_bytes(bytes(d[:2]), "little") if len(d) >= 2 else None,
                                "error_register": d[2] if len(d) >= 3 else None, "data": bytes(d[3:8]).hex()})
    if exp.device.sync.enabled:
        out[exp.device.sync.cob_id] = ("/canopen/SYNC", {"counter": ("-", "SYNC counter")},
                                       lambda d: {"counter": d[0] if d else None})
    out[0x000] = ("/canopen/NMT", {"command": ("-", "NMT command"), "node": ("-", "node id")},
                  lambda d: {"command": d[0] if len(d) > 0 else None, "node": d[1] if len(d) > 1 else None})
    return out


def _frames(w, channel, put, log_path: Path, dbs, line: Timeline, canopen_decoders: dict | None = None) -> None:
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
    co = {}
    for cid, (topic, props, fn) in (canopen_decoders or {}).items():
        co[cid] = (channel(topic, f"crane_hil.{topic.rsplit('/', 1)[-1]}", _schema(topic, props, kind=["number", "null"])),
                   topic, fn)
    for msg in read_bus_log(log_path):
        if msg.is_error_frame:
            continue
        t = line.of_wall(msg.timestamp)
        put(raw, "/can/raw", t, {"id": msg.arbitration_id, "extended": msg.is_extended_id, "rx": bool(msg.is_rx),
                                 "dlc": msg.dlc, "data": bytes(msg.data).hex()})
        hit_co = None if msg.is_extended_id else co.get(msg.arbitration_id)
        if hit_co is not None:
            try:
                put(hit_co[0], hit_co[1], t, hit_co[2](msg.data))
            except Exception:       # a malformed frame stays in /can/raw only
                pass
            continue
        hit = decoded.get(msg.arbitration_id)
        if hit is None or hit[0].is_extended_frame != msg.is_extended_id:
            continue
        m, ch, topic = hit
        try:
            vals = m.decode(bytes(msg.data), decode_choices=False)
        except Exception:          # a frame its DBC cannot decode stays in /can/raw only
            continue
        put(ch, topic, t, {k: (float(v) if not isinstance(v, (int, np.integer)) else int(v)) for k, v in vals.items()})
