"""The whole experiment's configuration: typed, frozen dataclasses loaded from TOML, validated once.

Precedence: dataclass defaults (Table I) < the named scenario < the TOML file < command-line options.
"""
from __future__ import annotations

import dataclasses
import math
import tomllib
import typing
from dataclasses import dataclass, field
from pathlib import Path

from controller.config import ControllerConfig, NominalParams, PdGains, SmcGains, TrajectoryConfig
from controller.errors import ConfigError, require
from controller.linkage import Linkage
from virtual_rig.plant import DisturbanceConfig, RigParams
from virtual_rig.scenarios import scenario_overrides
from virtual_rig.sensors import EncoderConfig, PsdConfig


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
        require(abs(tr.start_position - rig.initial_position) < 1e-3, "trajectory.start_position",
                tr.start_position, f"must equal rig.initial_position = {rig.initial_position} m")
        require(self.encoder.counts_per_rev == self.controller.nominal.counts_per_rev
                and self.encoder.gear_ratio == self.controller.nominal.gear_ratio,
                "encoder.counts_per_rev/gear_ratio", (self.encoder.counts_per_rev, self.encoder.gear_ratio),
                "must match controller.nominal.counts_per_rev/gear_ratio (both sides scale the same counts)")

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
