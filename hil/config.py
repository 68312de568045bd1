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
from hil.offline.effects import LoopEffectsConfig
from hil.offline.metrics import MetricsConfig
from hil.offline.sweep import SweepConfig
from runtime.config import RealtimeConfig, RecordingConfig, TelemetryConfig
from virtual_rig.config import RigProcessConfig
from virtual_rig.drive import DriveConfig
from virtual_rig.plant import DisturbanceConfig, RigParams
from virtual_rig.scenarios import scenario_overrides
from virtual_rig.sensors import EncoderConfig, PsdConfig


MAX_SENSOR_TIMEOUT_S = 1.0      # the SYNC pending list (drivers/device.py Sample) covers this at 10 kHz
MAX_CYCLES = 7_200_000          # 2 h at 1 kHz


@dataclass(frozen=True)
class SafetyConfig:
    """The controller process's safety supervisor (hil/process/control.py). Any of these stops the run safely."""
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
        # upper bounds: beyond these a check is off in all but name (the rig's LSPB v_max is 0.4 m/s,
        # its fastest swing within 20 deg ~80 deg/s)
        for name, top in (("lockstep_timeout_s", 600.0), ("first_contact_timeout_s", 600.0), ("enable_timeout_s", 60.0),
                          ("max_trolley_speed", 10.0), ("max_sway_rate_deg_s", 3600.0)):
            require(getattr(self, name) <= top, f"safety.{name}", getattr(self, name),
                    f"must be <= {top:g}: a larger value disables the check")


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
    recording: RecordingConfig = RecordingConfig()  # the raw bus traffic's file in the run folder
    protocol: ProtocolConfig = ProtocolConfig()    # CAN identifiers of protocol v1 (docs/protocol.md)
    drive: DriveConfig = DriveConfig()             # the virtual rig's servo drive (virtual_rig/drive.py)
    device: DeviceConfig = DeviceConfig()          # which device backends the controller talks to (drivers/device.py)
    metrics: MetricsConfig = MetricsConfig()       # how Table II is measured (hil/offline/metrics.py)
    sweep: SweepConfig = SweepConfig()             # robustness sweeps (hil sweep, hil/offline/sweep.py)
    loop_effects: LoopEffectsConfig = LoopEffectsConfig()   # offline: stale samples, late cycles (hil/offline/effects.py)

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

        require(self.safety.sensor_timeout_periods / self.control_rate_hz <= MAX_SENSOR_TIMEOUT_S,
                "safety.sensor_timeout_periods", self.safety.sensor_timeout_periods,
                f"is longer than {MAX_SENSOR_TIMEOUT_S:g} s at {self.control_rate_hz:g} Hz: a sensor that silent is gone")
        require(self.n_steps <= MAX_CYCLES, "trajectory.duration", self.trajectory.duration,
                f"is {self.n_steps} cycles at {self.control_rate_hz:g} Hz; at most {MAX_CYCLES} (the recording is "
                "reserved in memory at the start)")
        slowest = min(self.encoder.rate_hz, self.psd.rate_hz)
        require(self.safety.sensor_timeout_periods / self.control_rate_hz > 1.0 / slowest,
                "safety.sensor_timeout_periods", self.safety.sensor_timeout_periods,
                f"is shorter than one period of the slowest sensor ({slowest} Hz): every frame gap would stop the run")

    @property
    def dt(self) -> float:
        return 1.0 / self.control_rate_hz

    def rig_process(self) -> RigProcessConfig:
        """What `hil rig` needs of this experiment (virtual_rig/config.py)."""
        return RigProcessConfig(rig=self.rig, disturbances=self.disturbances, encoder=self.encoder, psd=self.psd,
                                drive=self.drive, protocol=self.protocol, device=self.device, realtime=self.realtime,
                                telemetry=self.telemetry, control_rate_hz=self.control_rate_hz,
                                sway_limit_deg=self.safety.sway_limit_deg)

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
        if p.is_dir():
            raise ConfigError(f"config file {str(p)!r}: is a folder; give the TOML file in it")
        if not p.is_file():
            raise ConfigError(f"config file {str(p)!r}: no such file")
        try:
            data = tomllib.loads(p.read_text(encoding="utf-8"))   # TOML is UTF-8, whatever the locale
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
    for table, key in (("dbc", "file"), ("cia402", "eds"), ("cia402", "dcf")):     # file names relative to the TOML's folder
        v = dev.get(table, {}).get(key) if isinstance(dev.get(table), dict) else None
        if isinstance(v, str) and v and base is not None and not Path(v).expanduser().is_absolute():
            data = _merge(data, {"device": {table: {key: str(base / Path(v).expanduser())}}})
    return _build(ExperimentConfig, data, "")


def to_dict(obj) -> dict:
    return dataclasses.asdict(obj)


def field_comments(cls) -> dict[str, str]:
    """Each field's comment in the dataclass's source (`name: type = default  # what, [unit]`), which
    `hil config show` prints beside its key: the code's one description of each setting."""
    import inspect
    import re
    try:
        src = inspect.getsource(cls)
    except (OSError, TypeError):
        return {}
    out: dict[str, str] = {}
    names = {f.name for f in dataclasses.fields(cls)}
    last = None
    for line in src.splitlines():
        m = re.match(r"\s{4}(\w+)\s*:[^#]*#\s*(.+?)\s*$", line)
        more = re.match(r"\s{8,}#\s*(.+?)\s*$", line)          # the comment goes on, under itself
        if m and m.group(1) in names and m.group(1) not in out:
            last = m.group(1)
            out[last] = m.group(2)
        elif more and last:
            out[last] += " " + more.group(1)
        else:
            last = None
    return out


# CAN identifiers read best in hex (272 is 0x110); node ids stay decimal, as CANopen tools show them
_HEX_KEYS = ("_id",)
_DECIMAL_KEYS = ("node_id", "master_node_id")


def to_toml(cfg: ExperimentConfig, comments: bool = True) -> str:
    """TOML text of the full configuration (`hil config show`, each run's config.toml), loadable by
    `load_config`; with `comments`, each key's description and unit from the code beside it."""
    lines: list[str] = []

    def fmt(v):
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, str):
            return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
        if isinstance(v, float):
            return repr(v) if math.isfinite(v) else ("inf" if v > 0 else "-inf")
        return repr(v)

    def emit(d: dict, prefix: str, obj):
        scalars = {k: v for k, v in d.items() if not isinstance(v, dict)}
        tables = {k: v for k, v in d.items() if isinstance(v, dict)}
        if prefix:
            lines.append(f"\n[{prefix}]")
        notes = field_comments(type(obj)) if comments and dataclasses.is_dataclass(obj) else {}
        for k, v in scalars.items():
            text = (f"0x{v:03X}" if isinstance(v, int) and not isinstance(v, bool) and v >= 0
                    and k.endswith(_HEX_KEYS) and k not in _DECIMAL_KEYS else fmt(v))
            line = f"{k} = {text}"
            lines.append(f"{line:<40}# {notes[k]}" if k in notes else line)
        for k, v in tables.items():
            emit(v, f"{prefix}.{k}" if prefix else k, getattr(obj, k, None))

    emit(to_dict(cfg), "", cfg)
    return "\n".join(lines).lstrip() + "\n"
