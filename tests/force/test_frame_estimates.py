"""Estimates of shared frames are made once, also when two threads ask for a frame at the same moment."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from farm_core.force.frame_estimates import FrameEstimates


def _frame(value: int) -> np.ndarray:
    f = np.full((4, 4), value, np.uint8)
    f.setflags(write=False)
    return f


def test_two_readers_of_one_frame_compute_it_once() -> None:
    """The recorder and the live view wake on the same publish: the second waits for the first's result."""
    cache: FrameEstimates[int] = FrameEstimates(8)
    frame = _frame(7)
    started, release = threading.Event(), threading.Event()
    calls: list[list[int]] = []

    def slow(indices: list[int]) -> list[int]:
        calls.append(indices)
        started.set()
        assert release.wait(5.0)
        return [int(frame[0, 0]) * 10 for _ in indices]

    got: list[list[int]] = []
    first = threading.Thread(target=lambda: got.append(cache.get([frame], "crop", slow)))
    first.start()
    assert started.wait(5.0)
    second = threading.Thread(target=lambda: got.append(cache.get([frame], "crop", slow)))
    second.start()
    second.join(0.2)
    assert second.is_alive()  # waiting for the first reader's result, not computing
    release.set()
    first.join(5.0)
    second.join(5.0)
    assert got == [[70], [70]] and calls == [[0]]
    assert (cache.computed, cache.shared) == (1, 1)


def test_tags_writeable_frames_duplicates_capacity_and_errors() -> None:
    cache: FrameEstimates[int] = FrameEstimates(2)
    calls: list[int] = []

    def compute_for(frames: list[np.ndarray]):  # type: ignore[no-untyped-def]
        def compute(indices: list[int]) -> list[int]:
            calls.append(len(indices))
            return [int(frames[i][0, 0]) for i in indices]

        return compute

    a, b, c = _frame(1), _frame(2), _frame(3)
    batch = [a, a, b]
    assert cache.get(batch, "crop", compute_for(batch)) == [1, 1, 2] and calls == [2]  # a once
    assert cache.get([a], "raw", compute_for([a])) == [1] and calls == [2, 1]  # another tag
    mutable = np.full((4, 4), 5, np.uint8)
    assert cache.get([mutable], "crop", compute_for([mutable])) == [5]
    mutable[:] = 6
    assert cache.get([mutable], "crop", compute_for([mutable])) == [6] and calls == [2, 1, 1, 1]
    assert cache.get([c], "crop", compute_for([c])) == [3] and len(cache) == 2  # b or a dropped
    n = len(calls)
    assert cache.get([c], "crop", compute_for([c])) == [3] and len(calls) == n

    def broken(indices: list[int]) -> list[int]:
        raise RuntimeError("estimator failed")

    d = _frame(4)
    with pytest.raises(RuntimeError, match="estimator failed"):
        cache.get([d], "crop", broken)
    assert cache.get([d], "crop", compute_for([d])) == [4]  # a failure is not remembered
    cache.clear()
    assert len(cache) == 0
    with pytest.raises(ValueError, match="capacity"):
        FrameEstimates(0)


def test_a_read_only_view_of_changing_memory_is_not_shared() -> None:
    base = np.zeros((4, 4), np.uint8)
    view = base.view()
    view.setflags(write=False)
    cache: FrameEstimates[int] = FrameEstimates(4)
    assert cache.get([view], "crop", lambda idx: [int(view.sum())]) == [0]
    base[:] = 1
    assert cache.get([view], "crop", lambda idx: [int(view.sum())]) == [16]
    assert cache.shared == 0


def test_a_waiter_computes_its_frame_itself_when_the_other_caller_fails() -> None:
    """The recorder's batch failing (say, on another frame) does not fail the live view's frame."""
    cache: FrameEstimates[int] = FrameEstimates(4)
    frame = _frame(3)
    started, release = threading.Event(), threading.Event()

    def failing(indices: list[int]) -> list[int]:
        started.set()
        assert release.wait(5.0)
        raise RuntimeError("another frame of the batch is broken")

    errors: list[BaseException] = []

    def owner() -> None:
        try:
            cache.get([frame], "crop", failing)
        except RuntimeError as err:
            errors.append(err)

    got: list[list[int]] = []
    first = threading.Thread(target=owner)
    first.start()
    assert started.wait(5.0)
    second = threading.Thread(target=lambda: got.append(cache.get([frame], "crop", lambda idx: [30])))
    second.start()
    second.join(0.2)
    release.set()
    first.join(5.0)
    second.join(5.0)
    assert got == [[30]] and len(errors) == 1
