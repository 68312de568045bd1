"""runtime/realtime.py: helper threads at SCHED_FIFO below the loop, each bounded to a share of a CPU."""
import os
import threading
import time

import pytest

from controller.errors import ConfigError
from runtime.config import RealtimeConfig
from runtime.realtime import HelperBudget, apply_realtime, promote_helpers, restore_realtime


def policy(tid: int) -> int:
    return os.sched_getscheduler(tid)


def fifo_or_skip(tid: int = 0, prio: int = 1) -> None:
    try:
        os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(prio))
    except PermissionError:
        pytest.skip("setting SCHED_FIFO needs CAP_SYS_NICE, which this user does not have")


class Helper:
    """A helper as promote_helpers sees it: a thread and its budget; `duty` of each 10 ms it burns CPU."""

    def __init__(self, duty: float, window_s: float = 0.3, run_s: float = 1.5):
        self.duty, self.window_s, self.run_s = duty, window_s, run_s
        self.budget = None
        self.policy_at_end = None
        self.go = threading.Event()
        self.thread = threading.Thread(target=self._run, name=f"helper{duty:g}", daemon=True)
        self.thread.start()

    def _run(self) -> None:
        self.budget = budget = HelperBudget(share=0.25, window_s=self.window_s)
        self.go.wait(5)
        end = time.monotonic() + self.run_s
        while time.monotonic() < end:
            t = time.monotonic()
            while time.monotonic() - t < 0.01 * self.duty:
                pass
            time.sleep(0.01 * (1 - self.duty))
            budget.check()
        self.policy_at_end = policy(0)


def test_a_helper_over_its_share_of_a_cpu_leaves_sched_fifo_and_one_under_it_stays():
    busy, light = Helper(duty=0.9), Helper(duty=0.05)
    for h in (busy, light):
        while h.budget is None:
            time.sleep(0.001)
        fifo_or_skip(h.thread.native_id)
        h.go.set()
    for h in (busy, light):
        h.thread.join(10)
    assert busy.budget.dropped is not None and "of a CPU" in busy.budget.dropped, busy.budget.dropped
    assert busy.policy_at_end == os.SCHED_OTHER
    assert light.budget.dropped is None and light.policy_at_end == os.SCHED_FIFO


def test_helpers_run_at_the_helper_priority_during_the_run_and_are_put_back_after():
    cfg = RealtimeConfig(sched_priority=10, helper_sched_priority=1, lock_memory=False, freeze_gc=False,
                         gil_switch_us=0)
    h = Helper(duty=0.02, run_s=3.0)
    before = policy(0)
    rt = apply_realtime(cfg)
    try:
        if policy(0) != os.SCHED_FIFO:
            pytest.skip(f"SCHED_FIFO not permitted here: {rt.report}")
        promote_helpers(rt, cfg, [h])
        assert policy(h.thread.native_id) == os.SCHED_FIFO
        assert os.sched_getparam(h.thread.native_id).sched_priority == 1
        assert any("helper threads helper0.02 at SCHED_FIFO 1" in line for line in rt.report), rt.report
    finally:
        restore_realtime(rt)
    assert policy(0) == before
    assert policy(h.thread.native_id) == os.SCHED_OTHER
    h.go.set()
    h.thread.join(10)


def test_no_helper_is_promoted_when_the_loop_did_not_get_sched_fifo():
    cfg = RealtimeConfig(sched_priority=0, lock_memory=False, freeze_gc=False, gil_switch_us=0)
    h = Helper(duty=0.02, run_s=0.1)
    rt = apply_realtime(cfg)
    promote_helpers(rt, cfg, [h])
    assert policy(h.thread.native_id) == os.SCHED_OTHER
    restore_realtime(rt)
    h.go.set()
    h.thread.join(10)


@pytest.mark.parametrize("loop", ["sched_priority", "rig_sched_priority"])
def test_a_helper_priority_not_below_its_loop_is_refused(loop):
    with pytest.raises(ConfigError, match=f"realtime.helper_sched_priority.*below realtime.{loop}"):
        RealtimeConfig(**{loop: 5}, helper_sched_priority=5)
