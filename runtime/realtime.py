"""OS real-time set-up for a cyclic process, and the sleep-then-spin wait.

Each step is tried, and reported; a step the OS does not permit (no CAP_SYS_NICE, a container,
RLIMIT_MEMLOCK) is skipped with a warning, never an error: the loop still runs, with more jitter.
"""
from __future__ import annotations

import ctypes
import gc
import os
import sys
import time
from dataclasses import dataclass, field

from runtime.config import RealtimeConfig

_MCL_CURRENT, _MCL_FUTURE = 1, 2


@dataclass
class RealtimeSetup:
    """What was applied: one line per step, for the start-up report and result.json."""
    report: list[str] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    _old_sched: tuple | None = None
    _gc_was_enabled: bool = True
    _old_switch: float | None = None

    def _ok(self, text: str) -> None:
        self.report.append(f"{text}: ok")

    def _skip(self, text: str, why: str) -> None:
        self.report.append(f"{text}: skipped ({why})")
        self.warnings.append(f"{text} not applied: {why}")


def apply_realtime(cfg: RealtimeConfig) -> RealtimeSetup:
    rt = RealtimeSetup()
    if cfg.sched_priority > 0:
        what = f"SCHED_FIFO priority {cfg.sched_priority}"
        try:
            rt._old_sched = (os.sched_getscheduler(0), os.sched_getparam(0))
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(cfg.sched_priority))
            rt._ok(what)
        except (OSError, AttributeError) as exc:
            rt._old_sched = None
            rt._skip(what, f"{type(exc).__name__}: {exc}")
    else:
        rt.report.append("SCHED_FIFO: off (realtime.sched_priority = 0)")
    if cfg.cpu >= 0:
        what = f"CPU affinity {{{cfg.cpu}}}"
        try:
            os.sched_setaffinity(0, {cfg.cpu})
            rt._ok(what)
        except (OSError, ValueError) as exc:
            rt._skip(what, f"{type(exc).__name__}: {exc}")
    else:
        rt.report.append("CPU affinity: unchanged (realtime.cpu = -1)")
    if cfg.lock_memory:
        what = "mlockall(MCL_CURRENT|MCL_FUTURE)"
        try:
            libc = ctypes.CDLL(None, use_errno=True)
            if libc.mlockall(_MCL_CURRENT | _MCL_FUTURE) != 0:
                err = ctypes.get_errno()
                rt._skip(what, f"errno {err} {os.strerror(err)}")
            else:
                rt._ok(what)
        except (OSError, AttributeError) as exc:
            rt._skip(what, str(exc))
    if cfg.gil_switch_us > 0:
        # A helper thread (recording, telemetry) holding the GIL must hand it back to the loop quickly;
        # CPython's default is 5 ms, five whole periods.
        rt._old_switch = sys.getswitchinterval()
        sys.setswitchinterval(cfg.gil_switch_us * 1e-6)
        rt._ok(f"GIL switch interval {cfg.gil_switch_us:g} us")
    if cfg.freeze_gc:
        rt._gc_was_enabled = gc.isenabled()
        gc.collect()
        gc.freeze()       # the objects alive now are never scanned again
        gc.disable()      # and no collection pauses a cycle during the run
        rt._ok("gc.freeze + gc.disable")
    return rt


def demote(rt: RealtimeSetup, why: str) -> bool:
    """Leave SCHED_FIFO for the normal scheduler during the run (once; True if it was applied): a
    process that cannot keep its clock never sleeps, and at FIFO priority it would then starve
    everything below it on its core, the controller's start-up included (seen in the emulating VM)."""
    if rt._old_sched is None or os.sched_getscheduler(0) != os.SCHED_FIFO:
        return False
    try:
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    except OSError:
        return False
    rt.report.append(f"SCHED_FIFO dropped for the normal scheduler: {why}")
    rt.warnings.append(f"SCHED_FIFO dropped: {why}")
    return True


def restore_realtime(rt: RealtimeSetup) -> None:
    """Back to a normal process (after the run: writing the recording must not run at FIFO priority)."""
    if rt._old_sched is not None:
        try:
            os.sched_setscheduler(0, rt._old_sched[0], rt._old_sched[1])
        except OSError:
            pass
    if rt._old_switch is not None:
        sys.setswitchinterval(rt._old_switch)
    if rt._gc_was_enabled:
        gc.enable()
    gc.unfreeze()


def background_thread() -> None:
    """Call at the start of a helper thread: it inherits the loop's SCHED_FIFO, and must not compete."""
    try:
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    except (OSError, AttributeError):
        pass


def wait_until(deadline: float, spin_s: float, clock=time.monotonic) -> float:
    """Sleep until `spin_s` before `deadline`, then busy-wait; returns the wake-up time (>= deadline)."""
    now = clock()
    if deadline - now > spin_s:
        time.sleep(deadline - now - spin_s)
        now = clock()
    while now < deadline:
        now = clock()
    return now
