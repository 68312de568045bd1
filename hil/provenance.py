"""What a run was made with, so it can be reproduced later: versions, git revision, host, interface,
wall-clock anchors. Written as run_info.json when a run starts (a crash keeps it) and into result.json."""
from __future__ import annotations

import datetime
import platform
import shlex
import socket
import subprocess
import sys
import time
from importlib import metadata
from pathlib import Path

KEY_PACKAGES = ("crane-hil", "python-can", "cantools", "canopen", "eclipse-zenoh", "numpy", "matplotlib")


def version() -> str:
    try:
        return metadata.version("crane-hil")
    except metadata.PackageNotFoundError:     # run from a source tree that is not installed
        return "unknown (not installed)"


def versions() -> dict[str, str | None]:
    out: dict[str, str | None] = {"python": platform.python_version()}
    for name in KEY_PACKAGES:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = None
    return out


def git_revision(where: Path = Path(__file__).resolve().parent) -> str | None:
    """The commit of the source tree this code runs from, '+dirty' with uncommitted changes; None
    outside a git checkout (an installed wheel) or without git."""
    try:
        rev = subprocess.run(["git", "-C", str(where), "rev-parse", "HEAD"], capture_output=True, text=True,
                             timeout=5.0)
        if rev.returncode != 0:
            return None
    except (OSError, subprocess.SubprocessError):
        return None
    try:       # on a slow file system (the VM's 9p share) status can take seconds: keep the revision
        # --no-optional-locks: a status cut short must not leave .git/index.lock behind in the checkout
        dirty = subprocess.run(["git", "--no-optional-locks", "-C", str(where), "status", "--porcelain",
                                "--untracked-files=no"],
                               capture_output=True, text=True, timeout=1.5)
        return rev.stdout.strip() + ("+dirty" if dirty.stdout.strip() else "")
    except (OSError, subprocess.SubprocessError):
        return rev.stdout.strip() + "+status-unknown"


def iso(t: float) -> str:
    return datetime.datetime.fromtimestamp(t, datetime.timezone.utc).isoformat(timespec="microseconds")


def run_info(interface: str | None, channel: str | None) -> dict:
    """Everything but the run's own results; `wall_clock_start` is when the run folder was set up."""
    now = time.time()
    return {"crane_hil": version(), "versions": versions(), "git_revision": git_revision(),
            "host": socket.gethostname(), "kernel": platform.release(), "platform": platform.platform(),
            # what to type to run it again (sys.argv[0] is hil/cli.py's path under `python -m hil.cli`)
            "python_executable": sys.executable, "command": ["hil", *sys.argv[1:]],
            "command_line": shlex.join(["hil", *sys.argv[1:]]),
            "interface": interface, "channel": channel, "wall_clock_start": iso(now)}


def wall_clock_of(monotonic_t: float) -> str:
    """The wall-clock time [UTC, ISO 8601] of a time.monotonic() reading taken in this process."""
    return iso(time.time() - time.monotonic() + monotonic_t)
