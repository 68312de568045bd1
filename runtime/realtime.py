"""OS real-time set-up for a cyclic process, and the sleep-then-spin wait.

Each step is tried, and reported; a step the OS does not permit (no CAP_SYS_NICE, a container,
RLIMIT_MEMLOCK) is skipped with a warning, never an error: the loop still runs, with more jitter.
"""
from __future__ import annotations

import ctypes
import gc
import os
import sys
import threading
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
    _helpers: list = field(default_factory=list)      # threads promote_helpers put at SCHED_FIFO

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
    for t in rt._helpers:
        try:
            if t.is_alive():
                os.sched_setscheduler(t.native_id, os.SCHED_OTHER, os.sched_param(0))
        except OSError:
            pass                # ended in between
    rt._helpers.clear()
    if rt._old_switch is not None:
        sys.setswitchinterval(rt._old_switch)
    if rt._gc_was_enabled:
        gc.enable()
    gc.unfreeze()


def _normal_scheduler() -> None:
    try:
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    except (OSError, AttributeError):
        pass


def background_thread() -> "HelperBudget":
    """Call at the start of a helper thread: it inherits the loop's SCHED_FIFO, and must not compete.
    Returns the budget the thread then checks at each of its wake-ups (`promote_helpers`)."""
    _normal_scheduler()
    return HelperBudget()


HELPER_CPU_SHARE = 0.25   # a helper using more of a CPU than this over HELPER_WINDOW_S leaves SCHED_FIFO
HELPER_WINDOW_S = 1.0


def promote_helpers(rt: RealtimeSetup, cfg: RealtimeConfig, helpers) -> None:
    """Put the run's helpers' threads (objects with `.thread` and `.budget`) at SCHED_FIFO
    `cfg.helper_sched_priority` (below the loop, above normal processes), only where the loop itself got
    SCHED_FIFO; `restore_realtime` puts them back. Why: the loop waits for the GIL whenever a
    helper holds it, and a helper at the normal scheduler holding it can lose its CPU to any busy process
    for a whole time slice (seen: sensors "silent" for 5-6 ms at load 4). Each helper bounds itself
    (`HelperBudget`), so a helper that cannot keep up never starves the host."""
    if cfg.helper_sched_priority == 0 or rt._old_sched is None:
        return
    names = []
    for h in helpers:
        t, end = h.thread, time.monotonic() + 2.0
        while h.budget is None and t.is_alive() and time.monotonic() < end:
            time.sleep(0.001)     # past its own background_thread(), which would undo this
        if t.native_id is None or not t.is_alive():
            continue
        try:
            os.sched_setscheduler(t.native_id, os.SCHED_FIFO, os.sched_param(cfg.helper_sched_priority))
            names.append(t.name)
            rt._helpers.append(t)
        except OSError as exc:
            rt._skip(f"helper thread {t.name} at SCHED_FIFO {cfg.helper_sched_priority}", f"{type(exc).__name__}: {exc}")
    if names:
        rt._ok(f"helper threads {', '.join(names)} at SCHED_FIFO {cfg.helper_sched_priority}, each bounded to "
               f"{HELPER_CPU_SHARE:.0%} of a CPU")


class HelperBudget:
    """Kept by a helper thread, `check()` at each of its wake-ups: once the thread used more than `share` of
    a CPU over a window while at SCHED_FIFO, it goes back to the normal scheduler for the rest of the run
    (`dropped` says why). A FIFO thread that cannot keep up never yields to normal processes: in the
    emulating VM a telemetry worker at FIFO 1 starved `hil scan` for minutes."""

    def __init__(self, share: float = HELPER_CPU_SHARE, window_s: float = HELPER_WINDOW_S,
                 clock=time.monotonic, cpu=time.thread_time):
        self.share, self.window_s, self._clock, self._cpu = share, window_s, clock, cpu
        self._t0, self._c0 = clock(), cpu()
        self.dropped: str | None = None

    def check(self) -> None:
        now = self._clock()
        if self.dropped is not None or now - self._t0 < self.window_s:
            return
        used = (self._cpu() - self._c0) / (now - self._t0)
        self._t0, self._c0 = now, self._cpu()
        if used > self.share and os.sched_getscheduler(0) == os.SCHED_FIFO:
            _normal_scheduler()
            self.dropped = (f"{threading.current_thread().name} used {used:.0%} of a CPU over {self.window_s:g} s: "
                            f"back to the normal scheduler")


def wait_until(deadline: float, spin_s: float, clock=time.monotonic) -> float:
    """Sleep until `spin_s` before `deadline`, then busy-wait; returns the wake-up time (>= deadline)."""
    now = clock()
    if deadline - now > spin_s:
        time.sleep(deadline - now - spin_s)
        now = clock()
    while now < deadline:
        now = clock()
    return now
