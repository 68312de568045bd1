"""Bring-up of a real rig: `hil control --dry-run` and `hil scan`.

Dry run: everything a run does except enabling the drive. The backends are started (NMT, SDO, PDO
mapping), the loop runs at the control rate sending only *disabled* drive commands (and SYNC
where configured), and the decoded values are printed live, with what the safety supervisor
would say, so wiring, signs and scaling can be checked with the drive off.

Scan: listens without sending anything and lists what is on the bus: identifiers with their rates
and lengths, CANopen nodes by heartbeat (with NMT state), and values decoded with the DBC files
given (protocol v1's crane.dbc always), for a first look at an unknown rig.
"""
from __future__ import annotations

import math
import time
from pathlib import Path

import can

from controller.errors import ConfigError
from controller.linkage import Linkage
from drivers.device import DISABLE, DeviceError, DeviceSet, DriveState
from runtime.realtime import wait_until
from hil.process.supervisor import Supervisor


def dry_run(exp, devices: DeviceSet, duration: float | None, out=print, stop=lambda: False,
            print_every_s: float = 0.2) -> int:
    """Returns 0 after `duration` s (None: until `stop()`), 2 if the devices do not come up, 3 if the
    supervisor objected at any time once samples came in (the first objection and the number of
    cycles it objected in are printed at the end). The drive is never sent an enable."""
    n = exp.controller.nominal
    lk = Linkage(n.l1, n.l2)
    sup = Supervisor(exp.safety, lk, exp.dt)
    try:
        devices.start(time.monotonic() + exp.safety.first_contact_timeout_s)
    except DeviceError as exc:
        out(f"dry-run: device start-up failed: {exc}")
        return 2
    out(f"dry-run: devices up ({exp.device.drive} drive, {exp.device.sway_sensor} sway sensor"
        f"{', SYNC 0x%03X' % exp.device.sync.cob_id if exp.device.sync.enabled else ''}); the drive stays "
        "disabled. Move the trolley and the load by hand and check signs and scale.")
    for d in devices.devices:                           # what start-up found and wrote (CiA 402: plan, mapping)
        st = d.stats()
        for line in st.get("startup", []):
            out(f"dry-run: {d.name} start-up: {line}")
        for pdo, entries in st.get("mapping", {}).items():
            out(f"dry-run: {d.name} {pdo} in force: {', '.join(entries)}")
    warned: set[str] = set()
    period = exp.dt
    t0 = time.monotonic()
    k, next_print, verdict = 0, t0, "no samples yet"
    objected, first = 0, None                        # cycles the supervisor objected in; the first (t, why)
    try:
        while not stop() and (duration is None or time.monotonic() - t0 < duration):
            now = wait_until(t0 + k * period, 0.0)
            devices.poll(now)
            devices.command(DISABLE)                  # disabled, never anything else (SYNC follows)
            r = devices.read(now)
            if r.crank_angle.count and r.sway_angle.count:
                verdict = sup.check(r, now, running=False) or "ok"
                if now - t0 > 0.5:
                    for w in at_rest_warnings(exp, r, lk):
                        if w not in warned:
                            warned.add(w)
                            out(f"dry-run: WARNING {w}")
            else:
                why = "; ".join(s.rejected_since for s in (r.crank_angle, r.sway_angle) if s.count == 0 and s.rejected_since)
                verdict = "waiting for samples" + (f": {why}" if why else "")
            if r.drive_state is DriveState.ENABLED:
                verdict = "THE DRIVE REPORTS ENABLED during a dry run: something else is commanding it"
            if verdict != "ok" and not verdict.startswith("waiting for samples"):
                objected += 1
                first = first or (now - t0, verdict)
            if now >= next_print:
                out(dry_run_line(now - t0, r, lk, verdict))
                next_print += print_every_s
            k += 1
    finally:
        devices.stop()
    out(f"dry-run: {k} cycles; supervisor at the end: {verdict}")
    if first is not None:
        out(f"dry-run: the supervisor objected in {objected} of {k} cycles, first at t={first[0]:.2f} s: {first[1]}")
    return 0 if verdict == "ok" and first is None else 3


def at_rest_warnings(exp, r, lk: Linkage) -> list[str]:
    """Values a rig at rest cannot show: a wrong unit, scale, sign or offset in the TOML."""
    out = []
    th = math.degrees(r.sway_angle.value)
    if abs(th) > 5.0:
        out.append(f"sway_angle {th:+.2f} deg at rest: a hanging load is within a few degrees; check [device.dbc] "
                   "unit, offset and sign (or the DBC's factor)" if exp.device.sway_sensor == "dbc" else
                   f"sway_angle {th:+.2f} deg at rest: a hanging load is within a few degrees; check the sensor's scale")
    x = lk.position(r.crank_angle.value)
    s = exp.safety
    if not s.position_min - 0.05 <= x <= s.position_max + 0.05:
        out.append(f"trolley_position {x:.3f} m outside the rail [{s.position_min}, {s.position_max}] m: check "
                   + ("[device.cia402] counts_per_crank_rev, position_offset and position_sign"
                      if exp.device.drive == "cia402" else "the encoder's counts per revolution and gear ratio"))
    return out


def dry_run_line(t: float, r, lk: Linkage, verdict: str) -> str:
    q, th = r.crank_angle, r.sway_angle
    x = lk.position(q.value) if q.count else math.nan
    cur = "" if math.isnan(r.measured_current) else f"  measured_current {r.measured_current:+.3f} A"
    return (f"dry-run t={t:6.2f} s  crank_angle {math.degrees(q.value):+9.3f} deg  trolley_position {x:.4f} m  "
            f"sway_angle {math.degrees(th.value):+7.3f} deg ({'valid' if th.valid else 'NOT VALID'})  "
            f"drive {r.drive_state.value}{cur}  samples {q.count}/{th.count}  supervisor: {verdict}")


# --- scan ------------------------------------------------------------------------

NMT = {0x00: "BOOT-UP", 0x04: "STOPPED", 0x05: "OPERATIONAL", 0x7F: "PRE-OPERATIONAL"}


def load_dbcs(dbc_files: list[Path]) -> list:
    """The DBC files as cantools databases; one that cannot be read or parsed is a ConfigError."""
    import cantools
    dbs = []
    for f in dbc_files:
        try:
            dbs.append(cantools.database.load_file(str(f)))
        except Exception as exc:           # OSError, and cantools' parser raises several kinds
            raise ConfigError(f"DBC {str(f)!r}: cannot be loaded ({type(exc).__name__}: {exc})") from None
    return dbs


def scan(bus: can.BusABC, duration: float, dbs: list, out=print) -> dict:
    """Listen for `duration` s (sending nothing); print and return what was seen. `dbs`: cantools
    databases to decode with (load_dbcs)."""
    seen: dict[tuple[int, bool], dict] = {}
    mux_cache: dict = {}
    errors = 0
    t0 = time.monotonic()
    while time.monotonic() - t0 < duration:
        try:
            msg = bus.recv(0.05)
        except (can.CanError, OSError, ValueError):
            errors += 1
            continue
        if msg is None:
            continue
        if msg.is_error_frame:
            errors += 1
            continue
        key = (msg.arbitration_id, msg.is_extended_id)
        e = seen.setdefault(key, {"count": 0, "dlcs": set(), "first": time.monotonic()})
        e["count"] += 1
        e["dlcs"].add(len(msg.data))
        e["last"] = bytes(msg.data)
        e["t_last"] = time.monotonic()
        page = _page(dbs, msg.arbitration_id, msg.is_extended_id, e["last"], mux_cache)
        if page is not None:                      # a multiplexed DBC message: the last frame of each page
            e.setdefault("pages", {})[page] = e["last"]
    wall = time.monotonic() - t0
    rows = []
    for (cid, ext), e in sorted(seen.items()):
        name, decoded = _decode(dbs, cid, ext, e["last"])
        if len(e.get("pages", {})) > 1:
            decoded = " | ".join(_decode(dbs, cid, ext, d)[1] for _, d in sorted(e["pages"].items()))
        note = _canopen_note(cid, ext, e["last"])
        rows.append({"id": f"0x{cid:08X}" if ext else f"0x{cid:03X}", "frames": e["count"],
                     "rate_hz": round(e["count"] / wall, 1), "dlc": sorted(e["dlcs"]), "last": e["last"].hex(),
                     "message": name, "decoded": decoded, "canopen": note})
    nodes = {r["canopen"].split()[1]: r["canopen"] for r in rows if r["canopen"].startswith("node ")}
    out(f"scan: {wall:.1f} s, {sum(e['count'] for e in seen.values())} frames, {len(rows)} identifiers, "
        f"{errors} error frames or receive errors; nothing was sent")
    for r in rows:
        extra = f"  {r['message']}: {r['decoded']}" if r["message"] else ""
        co = f"  [{r['canopen']}]" if r["canopen"] else ""
        out(f"  {r['id']:>10}  {r['rate_hz']:8.1f} Hz  dlc {','.join(map(str, r['dlc']))}  {r['last']:<16}{co}{extra}")
    if nodes:
        out("CANopen nodes by heartbeat: " + "; ".join(sorted(nodes.values())))
    return {"wall_s": round(wall, 2), "identifiers": rows, "errors": errors}


def _page(dbs, cid: int, ext: bool, data: bytes, cache: dict):
    """The multiplexer's raw value of a frame of a multiplexed DBC message (None: not one)."""
    key = (cid, ext)
    if key not in cache:
        cache[key] = None
        for db in dbs:
            try:
                m = db.get_message_by_frame_id(cid)
            except KeyError:
                continue
            mux = next((s for s in m.signals if s.is_multiplexer), None)
            if m.is_extended_frame == ext and mux is not None:
                cache[key] = (m, mux.name)
            break
    if cache[key] is None:
        return None
    m, name = cache[key]
    try:
        return m.decode(data, decode_choices=False)[name]
    except Exception:
        return None


def _decode(dbs, cid: int, ext: bool, data: bytes) -> tuple[str, str]:
    for db in dbs:
        try:
            m = db.get_message_by_frame_id(cid)
        except KeyError:
            continue
        if m.is_extended_frame != ext:
            continue
        try:
            vals = m.decode(data, decode_choices=True)
        except Exception as exc:
            return m.name, f"(does not decode: {exc})"
        return m.name, ", ".join(f"{k}={v:g}" if isinstance(v, (int, float)) else f"{k}={v}" for k, v in vals.items())
    return "", ""


def _canopen_note(cid: int, ext: bool, data: bytes) -> str:
    """What a frame is in CANopen's pre-defined connection set (a guess from the identifier)."""
    if ext:
        return ""
    fn, node = cid >> 7, cid & 0x7F
    if cid == 0x000:
        return "NMT command"
    if cid == 0x080:
        return "SYNC"
    if fn == 0xE and node and len(data) == 1:
        return f"node {node} heartbeat, {NMT.get(data[0] & 0x7F, hex(data[0]))}"
    if fn == 0x1 and node and len(data) == 8:
        return f"EMCY of node {node}, code 0x{data[0] | data[1] << 8:04X}"
    names = {0x3: "TPDO1", 0x4: "RPDO1", 0x5: "TPDO2", 0x6: "RPDO2", 0xB: "SDO response", 0xC: "SDO request"}
    if fn in names and node:
        return f"{names[fn]} of node {node}?"
    return ""
