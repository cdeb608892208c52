"""Estimates of shared tactile frames, each made once.

A device publishes its frames read-only (:func:`farm_core.devices.base.freeze_arrays`) to every reader:
while a person records with the live view open, the recorder's force stream and the live view ask the
estimator for the same frames, usually at the same moment (both wake on the same publish). A frame asked
for again gets the estimate made the first time; a frame asked for while another thread computes it
waits for that result instead of computing it a second time. Writeable frames are always computed: their
content may have changed since.

Frames are told apart by identity: an entry holds its frame, so the id cannot be reused by another array
while the entry exists.

A caller that waits runs at the pace of the one computing: the live view's FEATS thread may run at a lower
priority (``LiveViewConfig.thread_nice``), and the recorder's force stream then waits for it on the frames
both ask for. The recorder only falls behind by what the estimator takes anyway; it queues and batches.
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from collections.abc import Callable, Hashable, Sequence
from concurrent.futures import Future
from dataclasses import dataclass
from typing import Generic, TypeVar

import numpy as np
import numpy.typing as npt

T = TypeVar("T")


@dataclass(frozen=True)
class _Entry(Generic[T]):
    frame: npt.NDArray[np.generic]
    tag: Hashable
    result: Future[T]


def shareable(frame: object) -> bool:
    """Whether a frame can be told apart by identity: a read-only numpy array over read-only memory (a
    read-only view of a writeable array can still change under it)."""
    a: object = frame
    if not isinstance(a, np.ndarray):
        return False
    while isinstance(a, np.ndarray):
        if a.flags.writeable:
            return False
        a = a.base
    return True


class FrameEstimates(Generic[T]):
    """The results for the last ``capacity`` read-only frames, and those being computed (thread-safe).

    ``tag`` tells apart results of the same frame computed differently (e.g. raw sensor frame or crop).
    """

    def __init__(self, capacity: int) -> None:
        if capacity < 1:
            raise ValueError(f"capacity must be >= 1, got {capacity}")
        self.capacity = int(capacity)
        self._done: OrderedDict[int, _Entry[T]] = OrderedDict()
        self._pending: dict[int, _Entry[T]] = {}
        self._lock = threading.Lock()
        self._generation = 0
        #: frames computed here, and frames given a result computed for another caller (counters)
        self.computed = 0
        self.shared = 0

    def clear(self) -> None:
        """Forget every result (what they were computed with changed); computations under way still
        answer their own callers but are not kept."""
        with self._lock:
            self._generation += 1
            self._done.clear()
            self._pending.clear()

    def __len__(self) -> int:
        with self._lock:
            return len(self._done)

    def get(
        self, frames: Sequence[npt.NDArray[np.generic]], tag: Hashable, compute: Callable[[list[int]], list[T]]
    ) -> list[T]:
        """The result for every frame: remembered, awaited from another thread, or from
        ``compute(indices)``, which gets the indices into ``frames`` of those left (in one call, so it can
        batch them) and returns their results in that order. If the thread computing a frame another
        caller waits for fails, the waiter computes it itself (its own frames may be fine); an exception of
        this call's ``compute`` is raised here."""
        out: list[Future[T] | None] = [None] * len(frames)
        mine: list[tuple[int, Future[T]]] = []  # (index, the future this call resolves)
        claimed: dict[int, Future[T]] = {}  # frame id -> this call's future (a frame twice in one batch)
        with self._lock:
            generation = self._generation
            for i, f in enumerate(frames):
                key, share = id(f), shareable(f)
                if share:
                    if key in claimed:
                        out[i] = claimed[key]
                        continue
                    entry = self._done.get(key) or self._pending.get(key)
                    if entry is not None and entry.frame is f and entry.tag == tag:
                        if key in self._done:
                            self._done.move_to_end(key)
                        out[i] = entry.result
                        self.shared += 1
                        continue
                fut: Future[T] = Future()
                if share:
                    self._pending[key] = _Entry(f, tag, fut)
                    claimed[key] = fut
                out[i] = fut
                mine.append((i, fut))
            self.computed += len(mine)
        if mine:
            try:
                results = compute([i for i, _ in mine])
                if len(results) != len(mine):
                    raise RuntimeError(f"compute gave {len(results)} results for {len(mine)} frames")
            except BaseException as err:
                with self._lock:
                    for i, fut in mine:
                        self._drop_pending(frames[i], fut)
                        fut.set_exception(err)
                raise
            with self._lock:
                for (i, fut), r in zip(mine, results, strict=True):
                    entry = self._drop_pending(frames[i], fut)
                    if entry is not None and generation == self._generation:
                        key = id(frames[i])
                        self._done[key] = entry
                        self._done.move_to_end(key)
                        while len(self._done) > self.capacity:
                            self._done.popitem(last=False)
                    fut.set_result(r)
        own = {i for i, _ in mine}
        answers: dict[int, T] = {}
        retry: list[int] = []
        for i, waiting in enumerate(out):
            assert waiting is not None
            try:
                answers[i] = waiting.result()
            except Exception:
                if i in own:
                    raise
                retry.append(i)  # another caller's computation failed: not necessarily this frame
        if retry:
            answers.update(zip(retry, compute(retry), strict=True))
        return [answers[i] for i in range(len(frames))]

    def _drop_pending(self, frame: npt.NDArray[np.generic], fut: Future[T]) -> _Entry[T] | None:
        """Take this call's pending entry of ``frame`` (None if it is not there, e.g. after :meth:`clear`)."""
        entry = self._pending.get(id(frame))
        if entry is None or entry.result is not fut:
            return None
        del self._pending[id(frame)]
        return entry
