"""The project's error tree (python-can style): one root, subclasses that are also builtins.

Lives in the pure core so that controller/ and virtual_rig/ can raise it without
importing any shell package.
"""


class HilError(Exception):
    """Root of every error crane-hil raises on purpose."""


class ConfigError(HilError, ValueError):
    """A configuration value is invalid; the message names the field and the value."""


def require(ok: bool, field: str, value, why: str) -> None:
    """Raise ConfigError naming `field` unless `ok`."""
    if not ok:
        raise ConfigError(f"{field} = {value!r}: {why}")
