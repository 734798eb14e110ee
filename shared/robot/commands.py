"""Admission of arm commands by age: a stale command is dropped, never queued for later.

Commands carry the time they were made (`stamp_ns`, ns since the Unix epoch on the sender's clock; hosts are
expected to run NTP/PTP). A command older than `max_age_s` when it arrives, or when its turn comes, is
dropped and counted; so is one stamped further in the future than `future_tolerance_s` (a wrong clock, or a
replay with forged stamps). The inbox holds at most `capacity` commands: under a flood the excess is dropped
at once instead of piling up behind the motion in progress.
"""

from __future__ import annotations

import collections
import threading
import time
from dataclasses import dataclass


@dataclass
class DropCounts:
    stale: int = 0
    future: int = 0
    full: int = 0
    flushed: int = 0

    @property
    def total(self) -> int:
        return self.stale + self.future + self.full + self.flushed


class CommandInbox:
    """Thread-safe: `put` from a bus callback, `take` from the control thread."""

    def __init__(self, max_age_s: float = 0.2, capacity: int = 8, future_tolerance_s: float = 0.05,
                 clock_ns=time.time_ns):
        if not (max_age_s > 0 and capacity >= 1 and future_tolerance_s >= 0):
            raise ValueError("max_age_s must be > 0, capacity ≥ 1, future_tolerance_s ≥ 0")
        self.max_age_ns = int(max_age_s * 1e9)
        self.future_ns = int(future_tolerance_s * 1e9)
        self.capacity = capacity
        self.clock_ns = clock_ns
        self._queue: collections.deque = collections.deque()
        self._cond = threading.Condition()
        self.total = DropCounts()
        self._unreported = DropCounts()
        self.accepted = 0

    def _drop(self, kind: str) -> None:
        for counts in (self.total, self._unreported):
            setattr(counts, kind, getattr(counts, kind) + 1)

    def _age_problem(self, cmd, now_ns: int) -> str | None:
        age = now_ns - int(cmd.stamp_ns)
        if age > self.max_age_ns:
            return "stale"
        if -age > self.future_ns:
            return "future"
        return None

    def put(self, cmd) -> str | None:
        """Queue `cmd`; returns why it was dropped ("stale", "future", "full") or None."""
        problem = self._age_problem(cmd, self.clock_ns())
        with self._cond:
            if problem is None and len(self._queue) >= self.capacity:
                problem = "full"
            if problem is not None:
                self._drop(problem)
                return problem
            self._queue.append(cmd)
            self.accepted += 1
            self._cond.notify()
        return None

    def take(self, timeout_s: float):
        """The oldest command still fresh, or None after timeout_s; stale ones met on the way are dropped."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while True:
                while self._queue:
                    cmd = self._queue.popleft()
                    problem = self._age_problem(cmd, self.clock_ns())
                    if problem is None:
                        return cmd
                    self._drop(problem)
                left = deadline - time.monotonic()
                if left <= 0:
                    return None
                self._cond.wait(left)

    def flush(self) -> int:
        """Drop everything queued (after an e-stop: nothing sent before it may run after it)."""
        with self._cond:
            n = len(self._queue)
            self._queue.clear()
            for _ in range(n):
                self._drop("flushed")
            return n

    def unreported(self) -> DropCounts | None:
        """Drops since the last call (None if there were none), for a periodic summary report."""
        with self._cond:
            if self._unreported.total == 0:
                return None
            out, self._unreported = self._unreported, DropCounts()
            return out
