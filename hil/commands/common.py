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


# -- bounded numbers on the command line: argparse turns a ValueError here into "argument --x:
#    invalid ... value" and exit 2 (a NaN, a negative or an absurd value never reaches the run)

def bounded(kind, lo, hi, what: str):
    def parse(text: str):
        v = kind(text)
        if not (lo <= v <= hi):                   # also false for NaN
            raise ValueError(text)
        return v
    parse.__name__ = what                          # argparse names the type in its message
    return parse


seconds = bounded(float, 1e-3, 7 * 86400.0, "duration in s (finite, 0.001 s to 7 days)")
rate_hz = bounded(float, 100.0, 10000.0, "rate in Hz (100 to 10000)")
port = bounded(int, 1, 65535, "TCP port (1 to 65535)")
count = bounded(int, 1, 10_000_000, "count (1 to 10 000 000)")


def ip_host(text: str) -> str:
    """An IP address literal or localhost (a name would be looked up on the network)."""
    import ipaddress
    if text != "localhost":
        ipaddress.ip_address(text)
    return text


ip_host.__name__ = "IP address (e.g. 127.0.0.1)"


def output_dir(path: str, what: str):
    """Create the output folder `path` or say clearly why it cannot be (exit 2, no traceback)."""
    from pathlib import Path
    p = Path(path)
    try:
        p.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ConfigError(f"{what} {path}: cannot create the folder ({exc.strerror or exc})") from None
    return p


def output_file(path: str, what: str):
    """Check that file `path` can be written (its folder exists, it is not a folder): exit 2 otherwise."""
    import os
    from pathlib import Path
    p = Path(path)
    if p.is_dir():
        raise ConfigError(f"{what} {path}: is a folder; give a file name")
    parent = p.parent if str(p.parent) else Path(".")
    if not parent.is_dir():
        raise ConfigError(f"{what} {path}: folder {parent} does not exist")
    if not os.access(parent, os.W_OK) or (p.exists() and not os.access(p, os.W_OK)):
        raise ConfigError(f"{what} {path}: not writable")
    return p
