"""Fixtures that start real processes on real buses, and always clean them up.

Buses: `crane_local` (the default host-local bus, a channel of its own per test) everywhere;
SocketCAN `vcan0` for the tests marked `vcan`, wherever it exists (inside scripts/vcan-vm);
otherwise those skip with the reason. `udp_multicast` only where a test is about it (its exposure,
its junk datagrams). Set HIL_REQUIRE_VCAN=1 to turn such a skip into a failure (the CI's VM lane does).

Why only the marked tests on vcan0: under the VM's software emulation a process takes ~30 s to start
and a lockstep step ~40 ms, so the whole suite there took 50-65 min. The marked ones prove what
depends on SocketCAN (the codec, lockstep bit-identity on both device paths, real time, a dead peer,
a lost heartbeat, the watchdog and quick stop, an attack, the bring-up scan); every test runs on
`crane_local` in the host lane. The others' socketcan variants are deselected, not skipped.
"""
from __future__ import annotations

import itertools
import os
import signal
import subprocess
import sys
import threading
import time

import pytest

from drivers.bus import BusConfig, open_bus, vcan0_present

_ports = itertools.count(43200 + (os.getpid() % 500) * 4)
_channels = itertools.count()


def _local_channel() -> tuple[list[str], BusConfig]:
    ch = f"t{os.getpid()}-{next(_channels)}"
    return ["-i", "crane_local", "-c", ch], BusConfig("crane_local", ch)


def pytest_configure(config):
    config._hil_bus_counts = {}
    config.addinivalue_line("markers", "vcan: also run on SocketCAN vcan0 (the CI's VM lane); see tests/conftest.py")


def pytest_collection_modifyitems(config, items):
    keep, drop = [], []
    for item in items:
        on_vcan = "[socketcan" in item.nodeid
        (drop if on_vcan and item.get_closest_marker("vcan") is None else keep).append(item)
    if drop:
        config.hook.pytest_deselected(items=drop)
        items[:] = keep


def pytest_terminal_summary(terminalreporter, exitstatus, config):
    counts = config._hil_bus_counts
    if counts:
        text = ", ".join(f"{k}: {v} tests" for k, v in sorted(counts.items()))
        terminalreporter.write_line(f"buses exercised: {text}")


BUS_KINDS = ["local", "socketcan"]


@pytest.fixture(params=BUS_KINDS)
def bus_args(request):
    """Command-line bus options for a rig subprocess and a matching BusConfig for the test side."""
    kind = request.param
    if kind == "socketcan":
        if not vcan0_present():
            if os.environ.get("HIL_REQUIRE_VCAN") == "1":
                pytest.fail("vcan0 is required in this lane but does not exist")
            pytest.skip("no vcan0 on this machine (the kernel has no CAN); runs inside scripts/vcan-vm")
        args, cfg = ["-i", "socketcan", "-c", "vcan0"], BusConfig("socketcan", "vcan0")
    else:
        if os.environ.get("HIL_REQUIRE_VCAN") == "1" and os.environ.get("HIL_VCAN_ONLY") == "1":
            pytest.skip("vcan-only lane")
        args, cfg = _local_channel()
    counts = request.config._hil_bus_counts
    counts[f"{kind}"] = counts.get(kind, 0) + 1
    return args, cfg


@pytest.fixture
def host_bus_args(request):
    """The host bus only, for tests whose subject does not depend on the CAN interface (telemetry)."""
    counts = request.config._hil_bus_counts
    counts["local"] = counts.get("local", 0) + 1
    return _local_channel()


@pytest.fixture
def udp_bus_args(request):
    """python-can's udp_multicast (hop limit 0, a port of its own), for tests about that interface."""
    port = next(_ports)
    counts = request.config._hil_bus_counts
    counts["udp_multicast"] = counts.get("udp_multicast", 0) + 1
    return (["-i", "udp_multicast", "-c", "239.74.163.2", "--bus-kwargs", f"port={port}"],
            BusConfig("udp_multicast", "239.74.163.2", None, {"port": port}))


@pytest.fixture
def test_bus(bus_args):
    bus = open_bus(bus_args[1])
    yield bus
    bus.shutdown()


class Proc:
    """A `python -m hil.cli ...` subprocess; its output is collected line by line as it comes."""

    def __init__(self, argv: list[str]):
        self.argv = argv
        self.p = subprocess.Popen([sys.executable, "-m", "hil.cli", *argv], stdout=subprocess.PIPE,
                                  stderr=subprocess.STDOUT, text=True, bufsize=1)
        self.lines: list[str] = []
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        for line in self.p.stdout:
            self.lines.append(line.rstrip("\n"))

    @property
    def output(self) -> str:
        return "\n".join(self.lines)

    def wait_line(self, pred, timeout: float) -> str:
        """The first output line for which pred(line) holds; fails after `timeout` s or when the process ends."""
        end = time.monotonic() + timeout
        seen = 0
        while time.monotonic() < end:
            lines = self.lines
            for line in lines[seen:]:
                if pred(line):
                    return line
            seen = len(lines)
            if self.p.poll() is not None and not self._reader.is_alive():
                break
            time.sleep(0.05)
        raise AssertionError(f"no such line from {self.argv} within {timeout} s; output:\n{self.output}")

    def stop(self, sig=signal.SIGTERM, timeout: float = 30.0) -> str:
        if self.p.poll() is None:
            self.p.send_signal(sig)
        try:
            self.p.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            self.p.kill()
            self.p.wait()
        self._reader.join(timeout=10)
        return self.output

    def summary(self) -> dict:
        import json
        for line in self.lines:
            if line.startswith("rig summary "):
                return json.loads(line[len("rig summary "):])
        raise AssertionError(f"no summary in output:\n{self.output}")


def progress_time(line: str) -> float | None:
    """Simulation time of a `progress t=...` line, else None."""
    if not line.startswith("progress t="):
        return None
    return float(line.split("t=")[1].split()[0])


@pytest.fixture
def start_process():
    procs: list[Proc] = []

    def start(*argv: str) -> Proc:
        p = Proc(list(argv))
        procs.append(p)
        return p

    yield start
    for p in procs:
        if p.p.poll() is None:
            p.p.kill()
            p.p.wait()
