"""Opening a CAN bus the way python-can's own tools do: -i/-c/-b, python-can's config file and
CAN_* environment variables. With nothing configured: SocketCAN vcan0 if it exists, else the
host-local `crane_local` bus (drivers/localbus.py: Unix sockets in a 0700 folder, so only
this user's processes on this host can send or receive; no network socket at all).

udp_multicast stays available as an explicit choice, with hop limit 0 by default; but python-can
binds it to 0.0.0.0, so other hosts can send to it: a warning says so (docs/deployment.md).
"""
from __future__ import annotations

import argparse
import os
import socket
import sys
import time
from dataclasses import dataclass, field

import can
import can.cli

from controller.errors import ConfigError, HilError

DEFAULT_GROUP = "239.74.163.2"
DEFAULT_PORT = 43113
DEFAULT_LOCAL_CHANNEL = "crane"
UDP_WARNING = ("udp_multicast: python-can binds this bus to 0.0.0.0, so any host that can reach this one "
               "can send frames on it (and command the drive); use crane_local (the default) unless the "
               "host is isolated (docs/deployment.md)")


class BusError(HilError, OSError):
    """The bus could not be opened or used."""


@dataclass(frozen=True)
class BusConfig:
    interface: str | None = None
    channel: str | None = None
    bitrate: int | None = None
    options: dict = field(default_factory=dict)   # further python-can Bus keyword arguments


BUS_GROUP = ("bus: python-can's own options (can.cli.add_bus_arguments, as can.logger and can.player take them); "
             "unset ones come from CAN_INTERFACE/CAN_CHANNEL/CAN_BITRATE and ~/.canrc, else vcan0, else crane_local")
# the namespace attributes can.cli.add_bus_arguments may set besides interface/channel/bitrate
_BUS_EXTRAS = ("fd", "data_bitrate", "timing", "can_filters")


def add_bus_options(p: argparse.ArgumentParser) -> None:
    """python-can's bus flags exactly (-i -c -b --fd --data-bitrate --timing --filter --bus-kwargs), so a
    command line that works for can.logger works here; plus --bus-opt, the older spelling of --bus-kwargs."""
    can.cli.add_bus_arguments(p, filter_arg=True, group_title=BUS_GROUP)
    p.add_argument("--bus-opt", action="append", default=[], metavar="KEY=VALUE",
                   help="deprecated: use --bus-kwargs KEY=VALUE ... (repeatable)")


def bus_config_from_args(args, warn=None) -> BusConfig:
    opts = {k: getattr(args, k) for k in _BUS_EXTRAS if hasattr(args, k)}
    opts.update(getattr(args, "bus_kwargs", None) or {})
    legacy = getattr(args, "bus_opt", []) or []
    if legacy:
        (warn or (lambda t: print(f"warning: {t}", file=sys.stderr, flush=True)))(
            "--bus-opt is deprecated: use python-can's --bus-kwargs KEY=VALUE ... (hil rig/control/demo/bench "
            "take every python-can bus flag)")
    for item in legacy:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise ConfigError(f"--bus-opt {item!r}: expected KEY=VALUE")
        opts[key] = can.util.cast_from_string(value)
    return BusConfig(getattr(args, "interface", None), getattr(args, "channel", None), getattr(args, "bitrate", None),
                     opts)


def bus_argv(kw: dict) -> list[str]:
    """python-can command-line flags that open exactly the bus `kw` (resolve()'s output) describes, for a
    child process (hil demo, hil bench) to open the same bus."""
    argv = ["-i", str(kw["interface"]), "-c", str(kw["channel"])]
    extra = []
    for k, v in kw.items():
        if k in ("interface", "channel"):
            continue
        if k == "bitrate":
            argv += ["-b", str(v)]
        elif k == "fd":
            argv += ["--fd"] if v else []
        elif k == "data_bitrate":
            argv += ["--data-bitrate", str(v)]
        elif k == "timing":
            argv += ["--timing", *(f"{a}={b}" for a, b in dict(v).items())]
        elif k == "can_filters":
            argv += ["--filter", *(f"{f['can_id']:x}:{f['can_mask']:x}" for f in v)]   # python-can's own encoding
        else:
            extra.append(f"{k}={v}")
    return argv + (["--bus-kwargs", *extra] if extra else [])


def interface_echoes(bus: can.BusABC) -> bool:
    """Whether the interface hands a sender its own frames back (udp_multicast always does; python-can
    buses opened with receive_own_messages). Only then may a received frame be taken for an echo."""
    inner = getattr(bus, "_bus", bus)                   # through runtime.recording.TappedBus
    if type(inner).__name__ == "UdpMulticastBus":
        return True
    return bool(getattr(inner, "receive_own_messages", False))


class ReceiveErrors:
    """`bus.recv` that never raises: a receive error (a datagram the interface cannot unpack, such
    as junk on udp_multicast, or a bus fault) is counted and reads as "nothing received"; a bus that
    fails at once is not turned into a busy loop. Both processes read through one of these."""

    def __init__(self, bus: can.BusABC):
        self.bus = bus
        self.count = 0
        self.last: str | None = None

    def recv(self, timeout: float) -> can.Message | None:
        try:
            return self.bus.recv(timeout)
        except (can.CanError, OSError, ValueError) as exc:
            self.count += 1
            self.last = f"{type(exc).__name__}: {exc}"
            if timeout:
                time.sleep(min(timeout, 0.01))
            return None


def vcan0_present() -> bool:
    return os.path.exists("/sys/class/net/vcan0")


def resolve(cfg: BusConfig) -> dict:
    """The python-can Bus keyword arguments this configuration means."""
    given = {k: v for k, v in (("interface", cfg.interface), ("channel", cfg.channel), ("bitrate", cfg.bitrate))
             if v is not None}
    given.update(cfg.options)
    try:
        kw = dict(can.util.load_config(config=dict(given)))
    except can.CanInterfaceNotImplementedError as exc:
        if "interface" in given:
            raise ConfigError(f"interface = {given['interface']!r}: {exc}") from None
        kw = {}   # nothing configured anywhere: our default
    except (ValueError, TypeError) as exc:         # python-can's own checks, e.g. a port outside 0-65535
        raise ConfigError(f"bus options {given}: {exc}") from None
    if not kw.get("interface"):
        if vcan0_present():
            kw = {"interface": "socketcan", "channel": "vcan0", **given}
        else:
            kw = {"interface": "crane_local", "channel": DEFAULT_LOCAL_CHANNEL, **given}
    if kw["interface"] == "udp_multicast":
        kw.setdefault("hop_limit", 0)        # never send off the host by default
        kw.setdefault("port", DEFAULT_PORT)
        kw["channel"] = kw.get("channel") or DEFAULT_GROUP
        kw.pop("bitrate", None)
    kw = {k: v for k, v in kw.items() if v is not None}
    if kw["interface"] == "crane_local":
        kw["channel"] = kw.get("channel") or DEFAULT_LOCAL_CHANNEL
        kw.pop("bitrate", None)
    kw.pop("timing", None) if kw.get("interface") in ("udp_multicast", "virtual", "crane_local") else None
    return kw


def describe(kw: dict) -> str:
    extra = ", ".join(f"{k}={v}" for k, v in kw.items() if k not in ("interface", "channel"))
    return f"{kw.get('interface')}:{kw.get('channel')}" + (f" ({extra})" if extra else "")


def open_bus(cfg: BusConfig = BusConfig(), warn=None) -> can.BusABC:
    """The bus `cfg` means; `warn(text)` gets the udp_multicast exposure warning (default: stderr)."""
    kw = resolve(cfg)
    if kw["interface"] == "virtual":
        raise BusError("interface 'virtual' is python-can's in-process bus: its frames never leave the process "
                       "that sends them, and the rig and the controller are processes of their own; use crane_local "
                       "(the default: this host's processes) or udp_multicast")
    if kw["interface"] == "udp_multicast":
        (warn or (lambda t: print(f"warning: {t}", file=sys.stderr, flush=True)))(UDP_WARNING)
    try:
        bus = can.Bus(**kw)
    except (can.CanError, OSError, ValueError, ImportError) as exc:
        raise BusError(f"cannot open CAN bus {describe(kw)}: {exc}") from exc
    except TypeError as exc:          # an interface's own required arguments (vector, kvaser: channel; ...)
        raise BusError(f"cannot open CAN bus {describe(kw)}: {exc}; give -c CHANNEL and the interface's own "
                       "options with --bus-kwargs KEY=VALUE (python-can's documentation of that interface)") from exc
    if kw["interface"] == "udp_multicast":
        _grow_udp_buffer(bus)
    return bus


UDP_RCVBUF = 8 << 20    # 8 MiB: ~8 s of frames at 1 kHz with a junk flood beside them


def _grow_udp_buffer(bus) -> None:
    """A datagram costs ~1 KiB of the socket's buffer however short: the default 208 KiB holds
    0.2 s of a 1 kHz exchange with 400 junk datagrams/s beside it, so a process the host held up
    for longer lost real frames (a lockstep run then waited for an answer that never came). Forced
    past net.core.rmem_max where permitted (CAP_NET_ADMIN), else as far as that allows."""
    sock = getattr(getattr(bus, "_multicast", None), "_socket", None)
    if sock is None:
        return
    for opt in (getattr(socket, "SO_RCVBUFFORCE", 33), socket.SO_RCVBUF):
        try:
            sock.setsockopt(socket.SOL_SOCKET, opt, UDP_RCVBUF)
            return
        except OSError:
            continue
