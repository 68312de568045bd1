"""Typed configuration of the process infrastructure (runtime/): the OS real-time set-up and
telemetry over Zenoh, the recording. Part of the experiment's TOML ([realtime], [telemetry], [recording]);
validated once."""
from __future__ import annotations

import math
from dataclasses import dataclass

from controller.errors import require


@dataclass(frozen=True)
class RealtimeConfig:
    """OS real-time set-up of the controller process; each step is skipped with a warning where not permitted."""
    sched_priority: int = 80     # SCHED_FIFO priority 1..99; 0 keeps the normal scheduler
    rig_sched_priority: int = 70  # the virtual rig's (hil rig): real-time too, but below the controller, which
                                  # must win the CPU when both are due (0: the normal scheduler)
    cpu: int = -1                # pin the process to this CPU; -1 leaves the affinity alone
    lock_memory: bool = True     # mlockall(MCL_CURRENT | MCL_FUTURE)
    freeze_gc: bool = True       # gc.freeze() + gc.disable() for the run
    spin_us: float = 100.0       # busy-wait the last part of each period [us] (both processes spin: keep it short)
    gil_switch_us: float = 100.0  # sys.setswitchinterval for the run; 0 keeps CPython's 5 ms
    helper_sched_priority: int = 1  # > 0: the helper threads (telemetry, recording monitor, progress) at
                                    # SCHED_FIFO this priority for the run (only where the loop got SCHED_FIFO),
                                    # below the loop and above normal processes, so a helper holding the GIL
                                    # never waits for a busy neighbour's time slice; 0: off. At load 8-11 it
                                    # took the false stops from 8 in 20 runs to 1 in 10 (docs/performance.md)

    def __post_init__(self) -> None:
        require(0 <= self.sched_priority <= 99, "realtime.sched_priority", self.sched_priority, "must be in [0, 99]")
        require(0 <= self.rig_sched_priority <= 99, "realtime.rig_sched_priority", self.rig_sched_priority,
                "must be in [0, 99]")
        require(self.cpu >= -1, "realtime.cpu", self.cpu, "must be a CPU number or -1")
        require(0 <= self.spin_us <= 5000, "realtime.spin_us", self.spin_us, "must be in [0, 5000] us")
        require(0 <= self.helper_sched_priority <= 99, "realtime.helper_sched_priority", self.helper_sched_priority,
                "must be in [0, 99]")
        for name in ("sched_priority", "rig_sched_priority"):
            loop = getattr(self, name)
            require(self.helper_sched_priority < loop or loop == 0 or self.helper_sched_priority == 0,
                    "realtime.helper_sched_priority", self.helper_sched_priority,
                    f"must be below realtime.{name} ({loop}): a helper must never preempt its loop")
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
    history_s: float = 60.0                      # each publisher keeps this much for late joiners (0: none)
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
        require(0.0 <= self.history_s <= 3600.0, "telemetry.history_s", self.history_s,
                "must be in [0, 3600] s (the publisher holds it in memory)")

    def cache_samples(self, name: str) -> int:
        """How many messages of `name` (runtime.telemetry.PUBLISHED) make history_s."""
        period = {"telemetry": self.batch_ms / 1000.0, "timing": self.timing_period_s,
                  "rig/state": self.rig_state_period_s}.get(name)
        if period is None:                       # events: all of them (a run has tens)
            return 10_000
        return int(math.ceil(self.history_s / period)) + 2

    def key(self, *parts: str) -> str:
        return "/".join((self.key_prefix, self.rig_name, *parts))


# what python-can's can.Logger writes, by file extension (can.io.logger.MESSAGE_WRITERS)
LOG_FORMATS = (".log", ".asc", ".blf", ".csv", ".mf4", ".trc", ".txt", ".db")


@dataclass(frozen=True)
class RecordingConfig:
    """The run folder's recording of the raw bus traffic."""
    bus_log: str = "bus.log"     # file name in the run folder; its extension picks python-can's writer
    mcap: bool = False           # also write run.mcap (hil export --mcap) when the run ends

    def __post_init__(self) -> None:
        require(isinstance(self.mcap, bool), "recording.mcap", self.mcap, "must be true or false")
        name = self.bus_log
        require(isinstance(name, str) and name and "/" not in name and not name.startswith("."),
                "recording.bus_log", name, "must be a plain file name inside the run folder")
        suffix = "." + name.rsplit(".", 1)[-1].lower() if "." in name else ""
        if suffix == ".gz" and name.count(".") >= 2:
            suffix = "." + name.rsplit(".", 2)[-2].lower()
        require(suffix in LOG_FORMATS, "recording.bus_log", name,
                f"its extension must be one python-can's can.Logger writes: {', '.join(LOG_FORMATS)} (optionally + .gz)")
        if suffix == ".mf4":
            import importlib.util
            require(importlib.util.find_spec("asammdf") is not None, "recording.bus_log", name,
                    "MF4 needs the asammdf package: pip install 'crane-hil[mf4]'")
