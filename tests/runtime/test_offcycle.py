"""The off-cycle worker never blocks the caller: a full queue drops and counts; close drains."""
import threading
import time

from runtime.offcycle import BoundedWorker
from runtime.realtime import wait_until


def test_full_queue_drops_and_counts_and_close_handles_everything_queued():
    gate = threading.Event()
    got = []

    def slow(item):
        gate.wait()           # a sink that is stuck until released
        got.append(item)

    w = BoundedWorker("t", slow, maxsize=10, poll_s=0.001)
    time.sleep(0.05)
    accepted = []
    offers = threading.Thread(target=lambda: accepted.extend(w.offer(i) for i in range(100)))
    offers.start()
    offers.join(timeout=5.0)
    assert not offers.is_alive()                   # 100 offers into a stuck sink did not wait
    assert w.dropped == 100 - sum(accepted) and w.dropped >= 80
    gate.set()
    assert w.close(timeout=10)
    assert got == [i for i, ok in enumerate(accepted) if ok]   # in order, nothing accepted was lost
    assert w.stats()["handled"] == len(got) and w.stats()["errors"] == 0


def test_a_failing_sink_is_counted_not_fatal():
    def bad(item):
        if item == 3:
            raise OSError("disk full")

    w = BoundedWorker("t", bad, poll_s=0.001)
    for i in range(6):
        w.offer(i)
    assert w.close(timeout=10)
    st = w.stats()
    assert st["errors"] >= 1 and "disk full" in st["last_error"]


def test_wait_until_never_returns_before_the_deadline():
    for spin in (0.0, 2e-4):
        for _ in range(50):
            d = time.monotonic() + 0.001
            assert wait_until(d, spin) >= d
