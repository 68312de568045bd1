"""The whole experiment's configuration: typed, frozen dataclasses loaded from TOML, validated once.

Precedence: dataclass defaults (Table I) < the named scenario < the TOML file < command-line options.
"""
from __future__ import annotations

import dataclasses
import math
import tomllib
import typing
from dataclasses import dataclass
from pathlib import Path

from controller.config import ControllerConfig, TrajectoryConfig
from controller.errors import ConfigError, require
from controller.linkage import Linkage
from drivers.device_config import DeviceConfig
from drivers.protocol_v1.codec import ProtocolConfig
from virtual_rig.drive import DriveConfig
from virtual_rig.plant import DisturbanceConfig, RigParams
from virtual_rig.scenarios import scenario_overrides
from virtual_rig.sensors import EncoderConfig, PsdConfig


@dataclass(frozen=True)
class SafetyConfig:
    """The controller process's safety supervisor (hil/control.py). Any of these stops the run safely."""
    sensor_timeout_periods: float = 5.0   # encoder or PSD silent longer than this many control periods
    lockstep_timeout_s: float = 10.0      # lockstep: no ENCODER echo within this (a slow rig is not a fault)
    first_contact_timeout_s: float = 30.0  # no sensor frames at all after start-up
    enable_timeout_s: float = 1.0         # drive does not report ENABLED after the first ENABLE command
    position_min: float = 0.15            # soft limits on trolley_position [m]
    position_max: float = 1.45
    sway_limit_deg: float = 20.0          # |sway_angle| beyond this [deg]
    # Plausibility (a sample the plant cannot produce is spoofed or corrupt): 5x the LSPB's v_max, and
    # ~4x the fastest swing within the sway limit (20 deg at omega = sqrt(g/l) ~ 4 rad/s: 80 deg/s).
    max_trolley_speed: float = 2.0        # [m/s] between two ENCODER frames
    max_sway_rate_deg_s: float = 300.0    # [deg/s] between two PSD_ANGLE frames

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            require(isinstance(v, (int, float)) and math.isfinite(v), f"safety.{f.name}", v,
                    "must be a finite number")
        require(self.sensor_timeout_periods >= 1.0, "safety.sensor_timeout_periods", self.sensor_timeout_periods,
                "must be >= 1 control period")
        for name in ("lockstep_timeout_s", "first_contact_timeout_s", "enable_timeout_s",
                     "max_trolley_speed", "max_sway_rate_deg_s"):
            require(getattr(self, name) > 0, f"safety.{name}", getattr(self, name), "must be > 0")
        require(self.position_min < self.position_max, "safety.position_min/position_max",
                (self.position_min, self.position_max), "position_min must be below position_max")
        require(0 < self.sway_limit_deg <= 90, "safety.sway_limit_deg", self.sway_limit_deg, "must be in (0, 90] deg")


@dataclass(frozen=True)
class RealtimeConfig:
    """OS real-time set-up of the controller process; each step is skipped with a warning where not permitted."""
    sched_priority: int = 80     # SCHED_FIFO priority 1..99; 0 keeps the normal scheduler
    cpu: int = -1                # pin the process to this CPU; -1 leaves the affinity alone
    lock_memory: bool = True     # mlockall(MCL_CURRENT | MCL_FUTURE)
    freeze_gc: bool = True       # gc.freeze() + gc.disable() for the run
    spin_us: float = 100.0       # busy-wait the last part of each period [us] (both processes spin: keep it short)
    gil_switch_us: float = 100.0  # sys.setswitchinterval for the run; 0 keeps CPython's 5 ms

    def __post_init__(self) -> None:
        require(0 <= self.sched_priority <= 99, "realtime.sched_priority", self.sched_priority, "must be in [0, 99]")
        require(self.cpu >= -1, "realtime.cpu", self.cpu, "must be a CPU number or -1")
        require(0 <= self.spin_us <= 5000, "realtime.spin_us", self.spin_us, "must be in [0, 5000] us")
        require(0 <= self.gil_switch_us <= 5000, "realtime.gil_switch_us", self.gil_switch_us, "must be in [0, 5000] us")


_ENDPOINT_SCHEMES = ("tcp/", "udp/", "tls/", "quic/", "ws/", "unixsock-stream/")


def endpoints(text: str) -> list[str]:
    """Zenoh endpoints from a comma-separated setting ("" -> none)."""
    return [e.strip() for e in text.split(",") if e.strip()]


@dataclass(frozen=True)
class TelemetryConfig:
    """Live telemetry over Eclipse Zenoh (docs/telemetry.md). Safe default: peer mode, no multicast
    scouting, listening on loopback only. `config_file` (Zenoh's own JSON5) replaces mode/listen/connect."""
    enabled: bool = True
    key_prefix: str = "hil"
    rig_name: str = "crane1"                     # keys are <key_prefix>/<rig_name>/...
    mode: str = "peer"
    listen: str = "tcp/127.0.0.1:7447"           # the controller process (comma-separated endpoints)
    rig_listen: str = "tcp/127.0.0.1:7448"       # the rig process
    connect: str = ""
    config_file: str = ""
    batch_ms: float = 10.0                       # control-loop rows are published in batches this long
    timing_period_s: float = 1.0
    rig_state_period_s: float = 0.1
    queue_size: int = 100_000
    status_includes_config: bool = True          # false: the status queryables do not hand out the configuration

    def __post_init__(self) -> None:
        require(self.mode in ("peer", "client", "router"), "telemetry.mode", self.mode, "must be peer, client or router")
        for name in ("key_prefix", "rig_name"):
            v = getattr(self, name)
            parts = v.split("/") if name == "key_prefix" else [v.replace("/", "*")]   # rig_name: one chunk
            require(all(p and not any(c in p for c in "*$?# ") for p in parts), f"telemetry.{name}", v,
                    "must be plain key-expression chunks (no empty chunk, no * $ ? # or spaces)")
        for name in ("listen", "rig_listen", "connect"):
            for e in endpoints(getattr(self, name)):
                require(e.startswith(_ENDPOINT_SCHEMES), f"telemetry.{name}", e,
                        f"is not a Zenoh endpoint (expected one of {', '.join(_ENDPOINT_SCHEMES)}...)")
        require(1.0 <= self.batch_ms <= 1000.0, "telemetry.batch_ms", self.batch_ms, "must be in [1, 1000] ms")
        require(self.timing_period_s > 0 and self.rig_state_period_s > 0, "telemetry periods",
                (self.timing_period_s, self.rig_state_period_s), "must be > 0 s")
        require(self.queue_size >= 100, "telemetry.queue_size", self.queue_size, "must be >= 100")

    def key(self, *parts: str) -> str:
        return "/".join((self.key_prefix, self.rig_name, *parts))


@dataclass(frozen=True)
class ExperimentConfig:
    scenario: str = "paper"
    control_rate_hz: float = 1000.0
    controller: ControllerConfig = ControllerConfig()
    trajectory: TrajectoryConfig = TrajectoryConfig()
    rig: RigParams = RigParams()
    disturbances: DisturbanceConfig = DisturbanceConfig()
    encoder: EncoderConfig = EncoderConfig()
    psd: PsdConfig = PsdConfig()
    safety: SafetyConfig = SafetyConfig()
    realtime: RealtimeConfig = RealtimeConfig()
    telemetry: TelemetryConfig = TelemetryConfig()
    protocol: ProtocolConfig = ProtocolConfig()    # CAN identifiers of protocol v1 (docs/protocol.md)
    drive: DriveConfig = DriveConfig()             # the virtual rig's servo drive (virtual_rig/drive.py)
    device: DeviceConfig = DeviceConfig()          # which device backends the controller talks to (drivers/device.py)

    def __post_init__(self) -> None:
        require(100.0 <= self.control_rate_hz <= 10000.0, "control_rate_hz", self.control_rate_hz,
                "must be in [100, 10000] Hz")
        tr, rig = self.trajectory, self.rig
        lk = Linkage(self.controller.nominal.l1, self.controller.nominal.l2)
        for name, x in (("trajectory.start_position", tr.start_position),
                        ("trajectory end position (start_position + LSPB distance)", tr.end_position)):
            require(lk.x_min < x < lk.x_max, name, round(x, 6),
                    f"outside the linkage's reachable range ({lk.x_min:.3f}, {lk.x_max:.3f}) m")
            require(rig.travel_min <= x <= rig.travel_max, name, round(x, 6),
                    f"outside the rig's travel [{rig.travel_min}, {rig.travel_max}] m")
        sf = self.safety
        require(max(rig.travel_min, lk.x_min) <= sf.position_min and sf.position_max <= min(rig.travel_max, lk.x_max),
                "safety.position_min/position_max", (sf.position_min, sf.position_max),
                f"soft limits must lie within the rig's end stops [{rig.travel_min}, {rig.travel_max}] m "
                f"and the linkage's range ({lk.x_min:.3f}, {lk.x_max:.3f}) m")
        require(abs(tr.start_position - rig.initial_position) < 1e-3, "trajectory.start_position",
                tr.start_position, f"must equal rig.initial_position = {rig.initial_position} m")

        slowest = min(self.encoder.rate_hz, self.psd.rate_hz)
        require(self.safety.sensor_timeout_periods / self.control_rate_hz > 1.0 / slowest,
                "safety.sensor_timeout_periods", self.safety.sensor_timeout_periods,
                f"is shorter than one period of the slowest sensor ({slowest} Hz): every frame gap would stop the run")

    @property
    def dt(self) -> float:
        return 1.0 / self.control_rate_hz

    @property
    def n_steps(self) -> int:
        return int(round(self.trajectory.duration * self.control_rate_hz))


def _build(cls, table: dict, path: str):
    """Instantiate dataclass `cls` from a TOML table, rejecting unknown keys and wrong types."""
    if not isinstance(table, dict):
        raise ConfigError(f"{path}: expected a table, got {table!r}")
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    kwargs = {}
    for key, value in table.items():
        where = f"{path}.{key}" if path else key
        if key not in names:
            raise ConfigError(f"{where}: unknown setting (known: {', '.join(sorted(names))})")
        typ = hints[key]
        if dataclasses.is_dataclass(typ):
            kwargs[key] = _build(typ, value, where)
            continue
        if typ is float and isinstance(value, int) and not isinstance(value, bool):
            value = float(value)
        ok = isinstance(value, typ) and not (typ in (int, float) and isinstance(value, bool))
        if not ok:
            raise ConfigError(f"{where} = {value!r}: expected {typ.__name__}")
        kwargs[key] = value
    try:
        return cls(**kwargs)
    except ConfigError as exc:
        raise ConfigError(f"{path}: {exc}" if path else str(exc)) from None


def _merge(base: dict, over: dict) -> dict:
    out = dict(base)
    for k, v in over.items():
        out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def load_config(path: str | Path | None = None, overrides: dict | None = None) -> ExperimentConfig:
    """Defaults < scenario < TOML file < overrides (a nested dict, e.g. from the command line)."""
    data: dict = {}
    if path is not None:
        p = Path(path)
        if not p.is_file():
            raise ConfigError(f"config file {str(p)!r}: no such file")
        try:
            data = tomllib.loads(p.read_text())
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError(f"config file {str(p)!r}: not valid TOML: {exc}") from None
        except UnicodeDecodeError as exc:
            raise ConfigError(f"config file {str(p)!r}: not a text file ({exc.reason} at byte {exc.start})") from None
        except OSError as exc:
            raise ConfigError(f"config file {str(p)!r}: cannot be read ({exc.strerror})") from None
    data = _merge(data, overrides or {})
    scenario = data.get("scenario", ExperimentConfig.scenario)
    if not isinstance(scenario, str):
        raise ConfigError(f"scenario = {scenario!r}: expected a name")
    data = _merge(scenario_overrides(scenario), data)
    # The trajectory starts where the rig starts unless one of them says otherwise.
    rig_x0 = data.get("rig", {}).get("initial_position")
    tr_x0 = data.get("trajectory", {}).get("start_position")
    if rig_x0 is not None and tr_x0 is None:
        data = _merge(data, {"trajectory": {"start_position": rig_x0}})
    elif tr_x0 is not None and rig_x0 is None:
        data = _merge(data, {"rig": {"initial_position": tr_x0}})
    base = Path(path).resolve().parent if path is not None else None
    dev = data.get("device", {})
    for table, key in (("dbc", "file"), ("cia402", "eds")):     # file names relative to the TOML's folder
        v = dev.get(table, {}).get(key) if isinstance(dev.get(table), dict) else None
        if isinstance(v, str) and v and base is not None and not Path(v).expanduser().is_absolute():
            data = _merge(data, {"device": {table: {key: str(base / Path(v).expanduser())}}})
    return _build(ExperimentConfig, data, "")


def to_dict(obj) -> dict:
    return dataclasses.asdict(obj)


def to_toml(cfg: ExperimentConfig) -> str:
    """TOML text of the full configuration (`hil config show`), loadable by `load_config`."""
    lines: list[str] = []

    def fmt(v):
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, str):
            return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
        if isinstance(v, float):
            return repr(v) if math.isfinite(v) else ("inf" if v > 0 else "-inf")
        return repr(v)

    def emit(d: dict, prefix: str):
        scalars = {k: v for k, v in d.items() if not isinstance(v, dict)}
        tables = {k: v for k, v in d.items() if isinstance(v, dict)}
        if prefix:
            lines.append(f"\n[{prefix}]")
        for k, v in scalars.items():
            lines.append(f"{k} = {fmt(v)}")
        for k, v in tables.items():
            emit(v, f"{prefix}.{k}" if prefix else k)

    emit(to_dict(cfg), "")
    return "\n".join(lines).lstrip() + "\n"
