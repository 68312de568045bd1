"""Work done off the control cycle: a bounded queue drained by its own thread.

The cycle only calls `offer()`: a deque append (atomic under the GIL, no lock, no wake-up of the
worker), or, when the queue is full, a drop that is counted. The worker polls every `poll_s` and
runs below the loop (the normal scheduler, or SCHED_FIFO 1 bounded by runtime.realtime.promote_helpers),
so a slow disk or a slow subscriber cannot delay a control cycle.
Telemetry uses this (the recording is written by processes of its own: runtime/offprocess.py).
"""
from __future__ import annotations

import threading
import time
from collections import deque
from typing import Callable


class BoundedWorker:
    def __init__(self, name: str, handle: Callable[[object], None], maxsize: int = 100_000,
                 poll_s: float = 0.005, batch: Callable[[list], None] | None = None, idle_calls: bool = False):
        """`handle(item)` per item, or `batch(items)` per wake-up (whichever is given);
        `idle_calls`: call `batch([])` on wake-ups with nothing queued too (periodic work)."""
        self.name = name
        self.maxsize = maxsize
        self._dq: deque = deque()
        self._handle, self._batch = handle, batch
        self._poll = poll_s
        self._idle_calls = idle_calls and batch is not None
        self._closing = threading.Event()
        self.offered = 0
        self.dropped = 0
        self.handled = 0
        self.errors = 0
        self.last_error: str | None = None
        self.budget = None                  # runtime.realtime.HelperBudget, once the thread runs
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    def offer(self, item) -> bool:
        self.offered += 1
        if len(self._dq) >= self.maxsize:
            self.dropped += 1
            return False
        self._dq.append(item)
        return True

    def _take_all(self) -> list:
        dq, items = self._dq, []
        while dq:
            items.append(dq.popleft())
        return items

    def _process(self, items: list) -> None:
        try:
            if self._batch is not None:
                self._batch(items)
            else:
                for it in items:
                    self._handle(it)
            self.handled += len(items)
        except Exception as exc:    # a failing sink must not kill the worker, nor go unnoticed
            self.errors += 1
            self.last_error = f"{type(exc).__name__}: {exc}"

    @property
    def thread(self) -> threading.Thread:
        return self._thread

    def _run(self) -> None:
        from runtime.realtime import background_thread
        budget = self.budget = background_thread()
        while not self._closing.is_set():
            budget.check()
            items = self._take_all()
            if items:
                self._process(items)
            else:
                if self._idle_calls:
                    self._process(items)
                time.sleep(self._poll)
        self._process(self._take_all())

    def close(self, timeout: float = 30.0) -> bool:
        """Handle everything queued, then stop; True when it finished in time."""
        self._closing.set()
        self._thread.join(timeout)
        return not self._thread.is_alive()

    def stats(self) -> dict:
        return {"offered": self.offered, "handled": self.handled, "dropped": self.dropped, "errors": self.errors,
                "last_error": self.last_error}
