"""The frames waiting for the live view's force estimator: taken oldest first, each for a bounded time, the
newest never dropped; and the view built on it estimates every frame of a burst an estimate ran long in."""

from __future__ import annotations

import threading
import time
from types import SimpleNamespace

import numpy as np
import pytest

from app.live.frame_backlog import FrameBacklog

MS = 1_000_000


def test_frames_are_taken_oldest_first_while_none_has_waited_too_long() -> None:
    backlog: FrameBacklog[str] = FrameBacklog(max_wait_ns=50 * MS)
    backlog.put("a", 0)
    backlog.put("b", 40 * MS)
    assert len(backlog) == 2
    assert backlog.take(45 * MS) == "a"  # waited 45 ms: still shown
    assert backlog.take(46 * MS) == "b"
    assert backlog.take(47 * MS) is None
    assert backlog.dropped == 0


def test_a_frame_that_waited_too_long_gives_way_to_a_newer_one_but_the_newest_always_waits() -> None:
    backlog: FrameBacklog[str] = FrameBacklog(max_wait_ns=50 * MS)
    backlog.put("a", 0)
    backlog.put("b", 40 * MS)
    backlog.put("c", 80 * MS)  # "a" has waited 80 ms: dropped on arrival of "c"
    assert backlog.dropped == 1 and len(backlog) == 2
    assert backlog.take(200 * MS) == "c"  # "b" waited 160 ms and gives way; "c" is the newest
    assert backlog.dropped == 2
    backlog.put("d", 300 * MS)
    assert backlog.take(10_000 * MS) == "d"  # alone: kept however long it waited


def test_no_wait_keeps_only_the_newest_frame() -> None:
    backlog: FrameBacklog[int] = FrameBacklog(max_wait_ns=0)
    for i in range(5):
        backlog.put(i, i * 40 * MS)
    assert backlog.take(160 * MS) == 4
    assert backlog.dropped == 4


def test_an_estimator_that_does_not_keep_up_on_average_gets_only_the_newest_frame() -> None:
    """Estimates of 45 ms against frames every 40 ms: a waiting frame could never be caught up, so it
    gives way at once, and the estimates are as late as one estimate, not as the wait."""
    backlog: FrameBacklog[int] = FrameBacklog(max_wait_ns=50 * MS)
    for i in range(4):
        backlog.put(i, i * 40 * MS)
        backlog.done(45 * MS)
    assert backlog.mean_interval_ns == 40 * MS and backlog.mean_estimate_ns == 45 * MS
    assert not backlog.keeping_up
    assert backlog.dropped == 3 and len(backlog) == 1
    assert backlog.take(125 * MS) == 3
    two: FrameBacklog[int] = FrameBacklog(max_wait_ns=50 * MS, workers=2)  # two at once do keep up
    for i in range(3):
        two.put(i, i * 40 * MS)
        two.done(45 * MS)
    assert two.keeping_up and two.take(81 * MS) == 1 and two.dropped == 1


def test_a_negative_wait_or_no_worker_is_refused() -> None:
    with pytest.raises(ValueError, match=">= 0 ns"):
        FrameBacklog(max_wait_ns=-1)
    with pytest.raises(ValueError, match=">= 1 worker"):
        FrameBacklog(max_wait_ns=0, workers=0)


def test_a_waiter_wakes_for_a_frame_and_for_a_stop() -> None:
    backlog: FrameBacklog[str] = FrameBacklog(max_wait_ns=50 * MS)
    stop = threading.Event()
    assert backlog.wait(0.01, stop) is False
    threading.Timer(0.05, backlog.put, ("a", time.monotonic_ns())).start()
    assert backlog.wait(5.0, stop) is True
    assert backlog.take(time.monotonic_ns()) == "a"
    woke: list[float] = []

    def waiter() -> None:
        t0 = time.monotonic()
        backlog.wait(30.0, stop)
        woke.append(time.monotonic() - t0)

    th = threading.Thread(target=waiter)
    th.start()
    time.sleep(0.05)
    stop.set()
    backlog.wake_all()
    th.join(5.0)
    assert woke and woke[0] < 5.0


def test_the_view_estimates_every_frame_of_a_burst_in_which_one_estimate_ran_long() -> None:
    """One estimate takes 2.5 frame periods (a busy core), the rest a quarter of one: with a wait of three
    periods every frame's force is shown, in capture order; with no wait a frame that arrived during the
    long estimate gives way to the next one, as the view did before it kept a backlog."""
    from app.live import LiveView, LiveViewConfig, RigOnlyRuntime
    from farm_core.devices.samples import TactileFrame

    period_s = 0.04

    class Result:
        def __init__(self) -> None:
            self.estimate = type("Estimate", (), {"grid_n": np.zeros((3, 24, 32))})()
            self.normal_force_n = 0.0

    class SlowOnce:
        """A force pipeline whose second call takes 2.5 frame periods."""

        def __init__(self) -> None:
            self.calls = 0
            self.estimator = type("Estimator", (), {"shear": None})()

        def __call__(self, frame: TactileFrame) -> Result:
            self.calls += 1
            time.sleep(2.5 * period_s if self.calls == 2 else period_s / 4)
            return Result()

    def shown_of(max_wait_s: float) -> tuple[list[int], int]:
        view = LiveView(
            RigOnlyRuntime(None), LiveViewConfig(port=0, feats_max_wait_s=max_wait_s), force_pipeline=SlowOnce()
        )
        shown: list[int] = []
        view.force.show = lambda rig, frame, *rest: shown.append(frame.t_ns)
        rig = SimpleNamespace(tactile=None)  # no sensor of its own marker reference
        try:
            image = np.zeros((8, 8, 3), np.uint8)
            t0 = time.monotonic()
            for i in range(6):
                time.sleep(max(0.0, t0 + i * period_s - time.monotonic()))  # a 25 Hz sensor's schedule
                view.force.queue(rig, TactileFrame(t_ns=i, image=image))  # type: ignore[arg-type]
            deadline = time.monotonic() + 5.0
            while len(shown) + view.feats_skipped < 6 and time.monotonic() < deadline:
                time.sleep(0.01)
            return shown, view.feats_skipped
        finally:
            view.close()

    assert shown_of(3 * period_s) == ([0, 1, 2, 3, 4, 5], 0)
    assert shown_of(0.0) == ([0, 1, 3, 4, 5], 1)
