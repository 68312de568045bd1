"""`hil watch`: the view folds messages correctly, and the CLI works started before or after the run."""
import json
import time

import pytest

from hil.watch import WatchState
from tests.conftest import progress_time
from tests.runtime.test_telemetry import _ports

COLS = ["cycle", "time", "trolley_position", "trolley_position_cmd", "position_error", "trolley_velocity",
        "sway_angle", "sway_angle_cmd", "sliding", "disturbance_estimate", "accel_ref", "current_cmd", "saturated"]


def msg(k0, n):
    return {"v": 1, "columns": COLS, "rows": [[k, k * 1e-3, 0.3 + k * 1e-4, 0.3, 0.0, 0.0, 0.01, 0.0, 0.0, 0.0,
                                                0.0, 1.5, False] for k in range(k0, k0 + n)]}


def test_watch_state_counts_cycles_gaps_and_rate_and_renders_the_latest_values():
    w = WatchState(window_s=1.0)
    w.on_liveliness("hil/crane1/alive/control", True)
    w.on_sample("hil/crane1/telemetry", msg(0, 10), now=0.0)
    w.on_sample("hil/crane1/telemetry", msg(15, 10), now=0.5)      # cycles 10-14 never arrived
    w.on_sample("hil/crane1/events", {"process": "control", "kind": "state", "text": "RUNNING"}, now=0.5)
    assert w.rows == 20 and w.gaps == 5
    assert w.row_rate(now=0.9) == pytest.approx(20.0)
    assert w.row_rate(now=1.2) == pytest.approx(10.0)               # the first batch left the window
    view = w.render(now=0.9)
    assert "cycle     24" in view and "state RUNNING" in view and "control: up" in view
    assert "0.5730 deg" not in view and "+0.573 deg" in view        # sway shown in degrees
    w.on_liveliness("hil/crane1/alive/control", False)
    assert "control: gone" in w.render(now=0.9)


def test_a_watcher_joining_late_takes_the_state_from_the_status_and_counts_from_where_it_joined():
    w = WatchState(window_s=1.0)
    w.on_sample("hil/crane1/status", {"process": "control", "state": "RUNNING"}, now=0.0)
    w.on_sample("hil/crane1/telemetry", msg(440, 10), now=0.0)
    view = w.render(now=0.1)
    assert "state RUNNING" in view and "0 cycles missed (joined at cycle 440)" in view
    w.on_sample("hil/crane1/telemetry", msg(455, 10), now=0.2)      # 450-454 lost after joining
    assert w.gaps == 5 and "5 cycles missed (joined at cycle 440)" in w.render(now=0.3)
    w.on_sample("hil/crane1/telemetry", msg(0, 10), now=0.4)        # the next run starts
    assert w.gaps == 0 and "joined" not in w.render(now=0.5)


def raw_records(proc):
    return [json.loads(line) for line in proc.lines if line.startswith("{")]


def test_watch_raw_started_before_and_after_the_controller(start_process, host_bus_args, tmp_path):
    bus_args = host_bus_args
    cp, rp = next(_ports), next(_ports)
    connect = f"tcp/127.0.0.1:{cp},tcp/127.0.0.1:{rp}"
    before = start_process("watch", "--raw", "--zenoh-connect", connect, "--duration", "60")
    ctl = start_process("control", *bus_args[0], "--lockstep", "--case", "5", "--run-dir", str(tmp_path / "run"),
                        "--zenoh-listen", f"tcp/127.0.0.1:{cp}")
    before.wait_line(lambda s: "alive/control" in s and "PUT" in s, timeout=30)
    rig = start_process("rig", *bus_args[0], "--lockstep", "--zenoh-listen", f"tcp/127.0.0.1:{rp}")
    ctl.wait_line(lambda s: (progress_time(s) or 0) >= 2.0, timeout=120)
    after = start_process("watch", "--raw", "--zenoh-connect", connect, "--duration", "60")
    # and an independent client: zenoh-ext's own advanced subscriber, late too, with history
    import zenoh
    import zenoh.ext as zx
    conf = zenoh.Config()
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("connect/endpoints", json.dumps(connect.split(",")))
    plain_rows: list[int] = []
    session = zenoh.open(conf)
    plain_events: list[dict] = []

    def on_plain(smp):
        (plain_rows.append if str(smp.key_expr).endswith("/telemetry") else
         lambda b: plain_events.append(json.loads(b)))(smp.payload.to_bytes())
    adv = zx.declare_advanced_subscriber(session, "hil/crane1/**", on_plain,
                                         history=zx.HistoryConfig(detect_late_publishers=True))
    after.wait_line(lambda s: '"hil/crane1/telemetry"' in s, timeout=30)
    ctl.p.wait(timeout=300)
    ctl.stop()
    rig.stop()
    time.sleep(1.0)
    for w in (before, after):
        w.stop()
    adv.undeclare()
    session.close()
    assert ctl.p.returncode == 0, ctl.output
    bad = [b for b in plain_rows if not b.startswith(b'{"v"')]
    assert not bad, bad[:3]
    cycles = sorted({r[0] for b in plain_rows for r in json.loads(b)["rows"]})
    assert cycles == list(range(15001))                        # the publishers' cache, by Zenoh's own client
    ctl_events = {e["seq"]: (e["kind"], e["text"]) for e in plain_events if e.get("process") == "control" and "seq" in e}
    res_events = json.loads((tmp_path / "run" / "result.json").read_text())["events"]
    assert [ctl_events[k] for k in sorted(ctl_events)] == [(e["kind"], e["text"]) for e in res_events]
    first = [r for r in raw_records(before) if r["key"] == "hil/crane1/telemetry"]
    late = [r for r in raw_records(after) if r["key"] == "hil/crane1/telemetry"]
    cycles_first = [row[0] for r in first for row in r["payload"]["rows"]]
    cycles_late = [row[0] for r in late for row in r["payload"]["rows"]]
    assert cycles_first == list(range(15001))          # started before: every cycle
    assert len({r["payload"]["run"] for r in first + late}) == 1     # one publisher's run id on every batch
    # started 2 s into the run: the publishers' history gives it the run from cycle 0, in order, once
    assert cycles_late == list(range(15001))
    events = json.loads((tmp_path / "run" / "result.json").read_text())["events"]
    for w in (before, after):
        got = [r["payload"] for r in raw_records(w) if r["key"] == "hil/crane1/events"
               and r["payload"]["process"] == "control"]
        assert [e["seq"] for e in got] == list(range(len(got)))                  # every one, in order, once
        assert [(e["kind"], e["text"]) for e in got] == [(e["kind"], e["text"]) for e in events]
    gone = [r for r in raw_records(after) if r["key"] == "hil/crane1/alive/control" and r.get("liveliness")]
    assert [r["liveliness"] for r in gone] == ["PUT", "DELETE"]


def test_flat_lines_are_one_object_per_cycle_with_a_timestamp():
    from hil.watch import flat_lines
    lines = [json.loads(s) for s in flat_lines(msg(7, 3))]
    assert [r["cycle"] for r in lines] == [7, 8, 9] and lines[1]["timestamp"] == lines[1]["time"] == 8e-3
    assert lines[0]["current_cmd"] == 1.5 and set(COLS) <= set(lines[0])


def test_watch_flat_over_udp_and_the_foxglove_bridge_carry_every_cycle(start_process, host_bus_args, tmp_path):
    """A lockstep run's telemetry through `hil watch --flat --udp` (PlotJuggler's UDP/JSON server) and
    `hil foxglove` (served on loopback; what it serves is also written to an MCAP file we read back)."""
    import socket
    mcap_reader = pytest.importorskip("mcap.reader")
    pytest.importorskip("foxglove")
    bus_args = host_bus_args
    cp, rp, wsp = next(_ports), next(_ports), next(_ports)
    connect = f"tcp/127.0.0.1:{cp},tcp/127.0.0.1:{rp}"
    udp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    udp.bind(("127.0.0.1", 0))
    udp.settimeout(0.2)
    flat = start_process("watch", "--flat", "--udp", f"127.0.0.1:{udp.getsockname()[1]}", "--zenoh-connect",
                         connect, "--duration", "90")
    fox = start_process("foxglove", "--port", str(wsp), "--zenoh-connect", connect, "--duration", "90",
                        "--mcap", str(tmp_path / "served.mcap"))
    fox.wait_line(lambda s: s.startswith("foxglove: serving"), timeout=30)
    with socket.create_connection(("127.0.0.1", wsp), timeout=5):      # a WebSocket server, on loopback
        pass
    cfg = tmp_path / "c.toml"
    cfg.write_text("[trajectory]\nduration = 6.0\n")
    # the run starts at once: the viewers, waiting since before, connect only when Zenoh retries
    # (0.2-1 s later, a third of this lockstep run): the history gives them the rest
    ctl = start_process("control", *bus_args[0], "--lockstep", "--case", "5", "--run-dir", str(tmp_path / "run"),
                        "--config", str(cfg), "--zenoh-listen", f"tcp/127.0.0.1:{cp}")
    rig = start_process("rig", *bus_args[0], "--lockstep", "--zenoh-listen", f"tcp/127.0.0.1:{rp}")
    got = []
    end = time.monotonic() + 300
    while time.monotonic() < end and (not got or got[-1]["cycle"] < 6000):
        try:
            got.append(json.loads(udp.recv(65536)))
        except socket.timeout:
            if ctl.p.poll() is not None and got:
                break
    ctl.p.wait(timeout=300)
    ctl.stop()
    rig.stop()
    time.sleep(1.0)
    fox.stop()                                        # SIGTERM: writes the MCAP and says what it served
    flat.stop()
    assert ctl.p.returncode == 0, ctl.output
    assert [r["cycle"] for r in got] == list(range(6001))
    with open(tmp_path / "served.mcap", "rb") as f:
        served = [(sch, ch.topic, m) for sch, ch, m in mcap_reader.make_reader(f).iter_messages(log_time_order=False)]
    rows = [(m.log_time, json.loads(m.data)) for _, topic, m in served if topic == "/crane/row"]
    assert [r["cycle"] for _, r in rows] == list(range(6001))
    assert rows[100][1]["current_cmd"] == got[100]["current_cmd"]
    # on the run folder's timeline: a row at cycle 0's wall-clock time + its own time (lockstep: to the
    # microsecond of the two conversions of the same monotonic reading)
    res = json.loads((tmp_path / "run" / "result.json").read_text())
    import datetime
    t0 = datetime.datetime.fromisoformat(res["wall_clock_cycle0"]).timestamp()
    assert all(abs(t / 1e9 - (t0 + r["time"])) < 1e-3 for t, r in rows)
    # every channel with its schema; every event of the controller, on its cycle's time
    schemas = {topic: json.loads(sch.data) if sch and sch.data else None for sch, topic, _ in served}
    assert all(schemas.get(t) and schemas[t]["properties"] for t in ("/crane/row", "/crane/timing", "/crane/event"))
    events = [(m.log_time, json.loads(m.data)) for _, topic, m in served if topic == "/crane/event"]
    control = [(t, e) for t, e in events if e["process"] == "control"]
    assert [(e["kind"], e["text"]) for _, e in control] == [(e["kind"], e["text"]) for e in res["events"]]
    running = [t for t, e in control if e["kind"] == "state" and e["text"] == "RUNNING"][0]
    done = [t for t, e in control if e["kind"] == "state" and e["text"] == "DONE"][0]
    assert running <= rows[0][0] + 1e6 and done >= rows[-1][0] - 1e6


def test_the_feed_puts_history_that_comes_after_the_live_rows_back_in_order_once():
    from hil.watch import Feed
    out = []
    f = Feed(lambda k, p: out.append((k, p)), hold_s=2.0)

    def put(k0, n, now, run="r1"):
        m = {**msg(k0, n), "run": run}
        return f.put("hil/crane1/telemetry", m, json.dumps(m).encode(), now)

    assert put(30, 10, 0.0) is True                 # a run first seen at cycle 30: fetch its history
    assert out == []                                # held: its start may still come
    assert put(40, 10, 0.1) is False
    assert put(0, 10, 0.2) is False                 # the history, after the live rows
    assert put(10, 20, 0.2) is False
    assert put(20, 20, 0.3) is False                # overlaps: only the rows not yet out
    assert put(40, 10, 0.3) is False                # a whole duplicate
    cycles = [r[0] for _, p in out for r in p["rows"]]
    assert cycles == list(range(50)) and f.missed == 0 and f.duplicates == 2
    assert put(60, 5, 1.0) is False                 # 50-59 never come: held 2 s, then counted
    f.flush(2.9)
    assert [r[0] for r in out[-1][1]["rows"]] != list(range(60, 65))
    f.flush(3.0)
    assert [r[0] for r in out[-1][1]["rows"]] == list(range(60, 65)) and f.missed == 10
    assert put(5, 3, 3.1, run="r2") is True         # another run: its own sequence
    f.flush(5.2)
    assert f.joined_at == {"r2": 5} and "joined run r2 at cycle 5" in f.summary()
    ev = {"process": "control", "kind": "state", "text": "RUNNING", "run": "r1", "seq": 1}
    f.put("hil/crane1/events", ev, json.dumps(ev).encode(), 6.0)
    ev0 = {**ev, "text": "STARTING", "seq": 0}
    f.put("hil/crane1/events", ev0, json.dumps(ev0).encode(), 6.1)
    assert [p["text"] for k, p in out if k.endswith("/events")] == ["STARTING", "RUNNING"]


def _bad(**over):
    m = msg(0, 3)
    m.update(over)
    return m


MALFORMED = [
    ("hil/crane1/telemetry", {"columns": ["cycle", "x"], "rows": [[1, 2.0]]}),          # crashed watch: KeyError 'time'
    ("hil/crane1/telemetry", _bad(v=2)),
    ("hil/crane1/telemetry", _bad(rows=[[0] + [float("nan")] * 11 + [False]])),
    ("hil/crane1/telemetry", _bad(rows=[[0] + ["1"] * 11 + [False]])),
    ("hil/crane1/telemetry", _bad(rows=[[0] + [1.0] * 10 + [False]])),                  # one column short
    ("hil/crane1/telemetry", _bad(rows=[[5] + [1.0] * 11 + [False], [5] + [1.0] * 11 + [False]])),   # cycle repeated
    ("hil/crane1/telemetry", _bad(rows=[[True] + [1.0] * 11 + [False]])),
    ("hil/crane1/telemetry", _bad(rows=[])),
    ("hil/crane1/telemetry", [1, 2, 3]),
    ("hil/crane1/telemetry", None),
    ("hil/crane1/events", {"process": "control", "kind": 3, "text": "x"}),
    ("hil/crane1/timing", {"wake_jitter_us": {}}),
    ("hil/crane1/rig/state", {"t": "0", "trolley_position": 0.3, "sway_angle": 0.0, "drive_state": "X", "fault_code": "NONE"}),
    ("hil/crane1/rig/state", {"t": 0.0, "trolley_position": float("inf"), "sway_angle": 0.0, "drive_state": "X",
                              "fault_code": "NONE"}),
]


@pytest.mark.parametrize("key, payload", MALFORMED)
def test_viewers_count_and_drop_what_is_not_a_telemetry_message(key, payload):
    """Any local Zenoh peer can put on the key: the view, --flat and the Foxglove bridge drop it."""
    from hil.commands.foxglove_cmd import Bridge
    from hil.watch import flat_lines

    w = WatchState()
    w.on_sample("hil/crane1/telemetry", msg(0, 5), now=0.0)
    before = w.render(now=0.1)
    w.on_sample(key, payload, now=0.1)                 # never raises
    assert w.malformed == 1 and w.rows == 5 and w.messages == 1
    view = w.render(now=0.2)
    kept = [line for line in view.split("\n") if not line.startswith("DROPPED")]
    assert "DROPPED    1 malformed messages" in view and kept[2:] == before.split("\n")[2:]
    if key.endswith("/telemetry"):
        assert flat_lines(payload) == []

    logged = []

    class Channel:
        def __init__(self, topic, schema=None):
            self.topic = topic

        def log(self, m, log_time=None):
            logged.append((self.topic, m))

    FakeFoxglove = type("FakeFoxglove", (), {"Channel": Channel})

    b = Bridge(FakeFoxglove, "hil/crane1/**")
    b.on_sample(key, payload)
    assert logged == [] and b.malformed == 1
    b.on_sample("hil/crane1/telemetry", msg(0, 2))     # the real ones still pass
    assert [m["cycle"] for t, m in logged if t == "/crane/row"] == [0, 1] and b.malformed == 1


def test_the_messages_this_project_publishes_are_valid():
    from runtime.telemetry import invalid_sample
    assert invalid_sample("telemetry", msg(0, 200)) is None
    assert invalid_sample("events", {"process": "control", "kind": "state", "text": "RUNNING", "t_wall": 1.0}) is None
    assert invalid_sample("rig/state", {"t": 0.0, "trolley_position": 0.3, "sway_angle": 0.0, "crank_angle": 0.1,
                                        "drive_state": "DISABLED", "fault_code": "NONE", "current": 0.0}) is None


def test_two_publishers_of_rows_on_the_key_are_shown():
    w = WatchState(window_s=1.0)
    w.on_sample("hil/crane1/telemetry", {**msg(0, 5), "run": "aaaa"}, now=0.0)
    assert "WARNING" not in w.render(now=0.1)
    w.on_sample("hil/crane1/telemetry", {**msg(5, 5), "run": "bbbb"}, now=0.2)
    assert "WARNING    2 publishers of rows on the key (runs aaaa, bbbb)" in w.render(now=0.3)
    w.on_sample("hil/crane1/telemetry", {**msg(10, 5), "run": "bbbb"}, now=1.5)
    assert "WARNING" not in w.render(now=1.6)          # the other one stopped


def test_a_foxglove_client_connected_before_the_run_gets_every_channel_and_row_on_its_own_time(
        start_process, host_bus_args, tmp_path):
    """A client of the Foxglove WebSocket protocol written from its spec (tests/hil/ws_client.py),
    connected before the run: every channel advertised with its schema before its first message,
    every row from cycle 0 once and in order at t0 + its time, every event of the controller."""
    import datetime
    import socket
    import threading
    from tests.hil.ws_client import WsClient
    pytest.importorskip("foxglove")
    bus_args = host_bus_args
    cp, rp, wsp = next(_ports), next(_ports), next(_ports)
    fox = start_process("foxglove", "--port", str(wsp), "--zenoh-connect", f"tcp/127.0.0.1:{cp},tcp/127.0.0.1:{rp}",
                        "--duration", "120")
    fox.wait_line(lambda s: s.startswith("foxglove: serving"), timeout=30)
    # measured: foxglove-sdk serves foxglove.sdk.v1 only (docs/telemetry.md lists the viewers that work)
    old = WsClient(wsp, "foxglove.websocket.v1")
    assert old.status == 400
    old.close()
    ws = WsClient(wsp, "foxglove.sdk.v1")
    assert ws.status == 101 and ws.headers["sec-websocket-protocol"] == "foxglove.sdk.v1"
    channels, got, lock = {}, {}, threading.Lock()
    done = threading.Event()

    def read():
        ws.sock.settimeout(0.5)
        while not done.is_set():
            try:
                op, data = ws.frame()
            except socket.timeout:
                continue
            except (ConnectionError, OSError):
                return
            if op == 1:
                m = json.loads(data)
                if m.get("op") == "advertise":
                    subs = []
                    with lock:
                        for ch in m["channels"]:
                            channels[ch["id"]] = ch
                            subs.append({"id": ch["id"], "channelId": ch["id"]})
                    ws.send_json({"op": "subscribe", "subscriptions": subs})
            elif op == 2:
                sub, t, body = WsClient.message_data(data)
                with lock:
                    got.setdefault(channels[sub]["topic"], []).append((t, json.loads(body)))

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    time.sleep(1.0)                              # advertised and subscribed before the run
    with lock:
        before = {ch["topic"]: ch for ch in channels.values()}
    assert {"/crane/row", "/crane/timing", "/crane/event", "/rig/state"} <= set(before)
    assert all(json.loads(before[t]["schema"])["properties"] for t in ("/crane/row", "/crane/timing", "/crane/event"))
    cfg = tmp_path / "c.toml"
    cfg.write_text("[trajectory]\nduration = 6.0\n")
    ctl = start_process("control", *bus_args[0], "--lockstep", "--case", "5", "--run-dir", str(tmp_path / "run"),
                        "--config", str(cfg), "--zenoh-listen", f"tcp/127.0.0.1:{cp}")
    rig = start_process("rig", *bus_args[0], "--lockstep", "--zenoh-listen", f"tcp/127.0.0.1:{rp}")
    ctl.p.wait(timeout=300)
    ctl.stop()
    rig.stop()
    end = time.monotonic() + 20
    while time.monotonic() < end:
        with lock:
            if len(got.get("/crane/row", [])) >= 6001:
                break
        time.sleep(0.2)
    time.sleep(0.5)
    done.set()
    reader.join(timeout=5)
    ws.close()
    fox.stop()
    assert ctl.p.returncode == 0, ctl.output
    res = json.loads((tmp_path / "run" / "result.json").read_text())
    t0 = datetime.datetime.fromisoformat(res["wall_clock_cycle0"]).timestamp()
    rows = got["/crane/row"]
    assert [r["cycle"] for _, r in rows] == list(range(6001))
    assert all(abs(t / 1e9 - (t0 + r["time"])) < 1e-3 for t, r in rows)
    control = [e for _, e in got["/crane/event"] if e["process"] == "control"]
    assert [(e["kind"], e["text"]) for e in control] == [(e["kind"], e["text"]) for e in res["events"]]
