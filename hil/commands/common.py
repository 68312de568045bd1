"""Options shared by several sub-commands."""
from __future__ import annotations

import argparse

from controller.cases import CASES
from controller.errors import ConfigError
from hil.config import ExperimentConfig, _merge, load_config


def add_config_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", metavar="FILE", help="experiment configuration (TOML); see `hil config show`")
    p.add_argument("--scenario", help="named rig scenario (default: paper)")


def config_from_args(args, extra: dict | None = None) -> ExperimentConfig:
    over = _merge(dict(extra or {}), telemetry_overrides(args))
    if getattr(args, "scenario", None):
        over["scenario"] = args.scenario
    return load_config(args.config, over)


def case_list() -> str:
    """The defined cases for help texts, e.g. "1-5" (controller/cases.py)."""
    n = sorted(CASES)
    return f"{n[0]}-{n[-1]}" if n == list(range(n[0], n[-1] + 1)) else ",".join(map(str, n))


def parse_cases(text: str) -> list[int]:
    if text == "all":
        return sorted(CASES)
    try:
        case = int(text)
    except ValueError:
        raise ConfigError(f"case = {text!r}: expected one of {sorted(CASES)} or 'all'") from None
    if case not in CASES:
        raise ConfigError(f"case = {case}: unknown control case, choose one of {sorted(CASES)} or 'all'")
    return [case]


def add_telemetry_options(p: argparse.ArgumentParser, listen_field: str = "listen") -> None:
    g = p.add_argument_group("telemetry (Eclipse Zenoh; docs/telemetry.md)")
    g.add_argument("--zenoh-config", metavar="FILE", help="Zenoh's own JSON5 config (replaces mode/listen/connect)")
    g.add_argument("--zenoh-mode", choices=("peer", "client", "router"), help="Zenoh mode (default peer)")
    g.add_argument("--zenoh-listen", metavar="ENDPOINTS",
                   help=f"comma-separated endpoints to listen on (default telemetry.{listen_field})")
    g.add_argument("--zenoh-connect", metavar="ENDPOINTS", help="comma-separated endpoints to connect to")
    g.add_argument("--rig-name", help="the <rig> chunk of the keys (default crane1)")
    g.add_argument("--no-telemetry", action="store_true", help="publish nothing")
    p.set_defaults(_listen_field=listen_field)


def telemetry_overrides(args) -> dict:
    t = {}
    for opt, key in (("zenoh_config", "config_file"), ("zenoh_mode", "mode"), ("zenoh_connect", "connect"),
                     ("rig_name", "rig_name")):
        v = getattr(args, opt, None)
        if v is not None:
            t[key] = v
    if getattr(args, "zenoh_listen", None) is not None:
        t[args._listen_field] = args.zenoh_listen
    if getattr(args, "no_telemetry", False):
        t["enabled"] = False
    return {"telemetry": t} if t else {}
