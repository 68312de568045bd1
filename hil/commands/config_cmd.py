"""`hil config show`: print the full, validated configuration as TOML."""
from __future__ import annotations

from hil.commands.common import add_config_options, config_from_args
from hil.config import to_toml


def add_subparser(sub) -> None:
    p = sub.add_parser("config", help="show the effective configuration")
    p.add_argument("action", choices=["show"])
    add_config_options(p)
    p.set_defaults(func=run)


def run(args) -> int:
    print(to_toml(config_from_args(args)), end="")
    return 0
