"""The queues that samples travel through in the recorder: a tap on a device's publish path, and the worker
threads that encode or derive from what is queued."""

from __future__ import annotations

import queue
import threading
from collections.abc import Callable
from typing import Any

from farm_core.devices.base import Device


class QueueWorker:
    """A thread consuming one queue until :meth:`finish`: ``fn(item)`` per item, or ``batch_fn(items)`` on
    everything queued (up to ``max_batch``) when given."""

    def __init__(
        self,
        name: str,
        fn: Callable[[Any], None],
        maxsize: int,
        on_error: Callable[[str], None],
        batch_fn: Callable[[list[Any]], None] | None = None,
        max_batch: int = 1,
    ) -> None:
        self.name = name
        self.fn = fn
        self.batch_fn = batch_fn
        self.max_batch = max(1, max_batch)
        self.q: queue.Queue[Any] = queue.Queue(maxsize=maxsize)
        self.on_error = on_error
        self.closing = threading.Event()
        self.discard = threading.Event()
        self.thread = threading.Thread(target=self._run, name=f"rec-{name}", daemon=True)
        self.thread.start()

    def _run(self) -> None:
        while True:
            try:
                items = [self.q.get(timeout=0.05)]
            except queue.Empty:
                if self.closing.is_set():
                    return
                continue
            if self.batch_fn is not None:
                while len(items) < self.max_batch:
                    try:
                        items.append(self.q.get_nowait())
                    except queue.Empty:
                        break
            try:
                if not self.discard.is_set():
                    if self.batch_fn is not None:
                        self.batch_fn(items)
                    else:
                        self.fn(items[0])
            except Exception as err:
                self.on_error(f"{self.name}: {type(err).__name__}: {err}")
            finally:
                for _ in items:
                    self.q.task_done()

    def offer(self, item: Any) -> bool:
        """Queue ``item`` unless the queue is full; True when queued."""
        try:
            self.q.put_nowait(item)
            return True
        except queue.Full:
            return False

    def finish(self, timeout_s: float) -> int:
        """Process what is queued, waiting at most ``timeout_s``; returns how many items were left undone."""
        self.closing.set()
        self.thread.join(timeout_s)
        if not self.thread.is_alive():
            return 0
        self.discard.set()
        return self.q.qsize() + 1  # the queue and (about) the batch in progress


class SampleTap:
    """Receives every sample a device publishes, in order, through :meth:`Device.subscribe`.

    ``Device.read`` returns only the newest sample, so a reader that wakes after two quick publishes (the
    simulation publishes in 10 ms bursts; a driver may deliver a backlog) loses one. The tap queues each
    sample on the publishing thread at the cost of one queue put, and is removed when the episode ends.
    """

    def __init__(self, dev: Device[Any]) -> None:
        self.dev = dev
        self.q: queue.SimpleQueue[Any] = queue.SimpleQueue()
        self._unsubscribe = dev.subscribe(self.q.put)

    def remove(self) -> None:
        """Stop receiving samples."""
        self._unsubscribe()


def single(batch: Callable[[list[Any]], None]) -> Callable[[Any], None]:
    """``batch`` as a function of one item."""

    def one(item: Any) -> None:
        batch([item])

    return one
