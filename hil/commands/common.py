"""Options shared by several sub-commands."""
from __future__ import annotations

import argparse

from controller.cases import CASES
from controller.errors import ConfigError
from hil.config import ExperimentConfig, load_config


def add_config_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", metavar="FILE", help="experiment configuration (TOML); see `hil config show`")
    p.add_argument("--scenario", help="named rig scenario (default: paper)")


def config_from_args(args, extra: dict | None = None) -> ExperimentConfig:
    over = dict(extra or {})
    if getattr(args, "scenario", None):
        over["scenario"] = args.scenario
    return load_config(args.config, over)


def parse_cases(text: str) -> list[int]:
    if text == "all":
        return sorted(CASES)
    try:
        case = int(text)
    except ValueError:
        raise ConfigError(f"case = {text!r}: expected a number 1-5 or 'all'") from None
    if case not in CASES:
        raise ConfigError(f"case = {case}: unknown control case, choose one of {sorted(CASES)} or 'all'")
    return [case]
