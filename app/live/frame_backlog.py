"""The tactile frames waiting for the live view's force estimator, oldest first, each for a bounded time.

While the estimator keeps up on average (its mean time per frame, over its workers, below the mean interval
between frames), a frame waits while a worker finishes an earlier one, so that one estimate that ran long
(a busy core) is caught up by the next ones instead of costing the frame that arrived meanwhile; a frame
that has waited longer than ``max_wait_ns`` gives way to a newer one. While the estimator does not keep up,
no waiting frame can be caught up, and only the newest one waits: the estimates show the newest frames the
estimator has time for, as late as one estimate, never a backlog. The newest frame always waits, however
long: it is the one to show.
"""

from __future__ import annotations

import threading
from collections import deque
from typing import Generic, TypeVar

T = TypeVar("T")

#: weight of the newest interval or estimate time in the running means (about the last eight count)
MEAN_WEIGHT = 1.0 / 8.0


class FrameBacklog(Generic[T]):
    """Items (frames) in arrival order with the host time (ns) each arrived, for ``workers`` estimators;
    thread-safe."""

    def __init__(self, max_wait_ns: int, workers: int = 1) -> None:
        if max_wait_ns < 0:
            raise ValueError(f"a frame's wait must be >= 0 ns, got {max_wait_ns}")
        if workers < 1:
            raise ValueError(f"a backlog needs >= 1 worker, got {workers}")
        self.max_wait_ns = max_wait_ns
        self.workers = workers
        self._items: deque[tuple[int, T]] = deque()
        self._cond = threading.Condition()
        self._last_put_ns: int | None = None
        #: running means (ns) of the interval between frames and of one estimate (None: none seen yet)
        self.mean_interval_ns: float | None = None
        self.mean_estimate_ns: float | None = None
        #: frames that gave way to a newer one before a worker took them
        self.dropped = 0

    def __len__(self) -> int:
        with self._cond:
            return len(self._items)

    @staticmethod
    def _mean(mean: float | None, value: float) -> float:
        return value if mean is None else mean + MEAN_WEIGHT * (value - mean)

    @property
    def keeping_up(self) -> bool:
        """Whether the workers estimate frames on average faster than they arrive (True until both are known)."""
        with self._cond:
            return self._keeping_up()

    def _keeping_up(self) -> bool:
        if self.mean_interval_ns is None or self.mean_estimate_ns is None:
            return True
        return self.mean_estimate_ns / self.workers < self.mean_interval_ns

    def _expire(self, now_ns: int) -> None:
        wait_ns = self.max_wait_ns if self._keeping_up() else 0
        while len(self._items) > 1 and now_ns - self._items[0][0] > wait_ns:
            self._items.popleft()
            self.dropped += 1

    def put(self, item: T, now_ns: int) -> None:
        """Add ``item``, arrived at ``now_ns``, and drop the waiting ones that can no longer be shown."""
        with self._cond:
            if self._last_put_ns is not None and now_ns > self._last_put_ns:
                self.mean_interval_ns = self._mean(self.mean_interval_ns, now_ns - self._last_put_ns)
            self._last_put_ns = now_ns
            self._items.append((now_ns, item))
            self._expire(now_ns)
            self._cond.notify()

    def take(self, now_ns: int) -> T | None:
        """The oldest item that may still be shown at ``now_ns`` (the newest one in any case), or None when
        none waits."""
        with self._cond:
            self._expire(now_ns)
            return self._items.popleft()[1] if self._items else None

    def done(self, estimate_ns: int) -> None:
        """Count one estimate a worker finished, which took ``estimate_ns``."""
        with self._cond:
            self.mean_estimate_ns = self._mean(self.mean_estimate_ns, max(0, estimate_ns))

    def wait(self, timeout_s: float, stop: threading.Event | None = None) -> bool:
        """Wait up to ``timeout_s`` for an item, or until ``stop`` is set and :meth:`wake_all` was called;
        True when an item waits."""
        with self._cond:
            self._cond.wait_for(lambda: bool(self._items) or (stop is not None and stop.is_set()), timeout_s)
            return bool(self._items)

    def wake_all(self) -> None:
        """Wake every waiter (to let it see its ``stop``)."""
        with self._cond:
            self._cond.notify_all()
