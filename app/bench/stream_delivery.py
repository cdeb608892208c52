"""Which image updates of a live-view stream reached a client, when, and at what rate.

The view records every update it queues (:class:`app.live.streams.SentImage`: when, the sample's capture time
on the host and on the device clock, and a key of the encoded image); a client records when each update
arrived and the key of the image it carried. :func:`match_arrivals` pairs the two, so every received image
is traced to the sample it shows. :func:`delivery_in_window` then counts, on the source's own frame grid,
which of the samples captured in a window reached the client, and reads the rate over the wall time those
samples span: a source at R Hz whose every sample arrives reads exactly R, with no rounding by where the
window happens to start.
"""

from __future__ import annotations

import bisect
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from app.live.streams import SentImage


@dataclass(frozen=True)
class Delivery:
    """One received image update and the sample it showed (ns; host monotonic unless named device)."""

    sent: SentImage
    arrival_ns: int
    #: False when the image was one of a run of equal images that lost some, so the sample is a guess
    exact: bool = True


@dataclass(frozen=True)
class Run:
    """Consecutive sends of one image (equal keys), ``sends[start:stop]``, and how many of them arrived.
    When fewer arrived than were sent, the client cannot tell which (``exact`` is False)."""

    start: int
    stop: int
    arrived: int

    @property
    def exact(self) -> bool:
        return self.arrived == self.stop - self.start


@dataclass(frozen=True)
class Matching:
    """What :func:`match_arrivals` found: the deliveries (oldest first), the runs of equal images (of the
    sends up to the last arrival), and when the arrivals no recorded send explains arrived (the image a
    panel starts with; a send that left the view's bounded record)."""

    deliveries: list[Delivery]
    runs: list[Run]
    unmatched_ns: list[int]


def _runs(sends: Sequence[SentImage]) -> list[tuple[int, int]]:
    """``(start, stop)`` of each maximal run of equal keys in ``sends``."""
    out: list[tuple[int, int]] = []
    start = 0
    for i in range(1, len(sends) + 1):
        if i == len(sends) or sends[i].key != sends[start].key:
            out.append((start, i))
            start = i
    return out


def match_arrivals(sends: Sequence[SentImage], arrivals: Sequence[tuple[int, int]]) -> Matching:
    """Pair received updates with the sends they carried.

    ``sends`` are in the order the view queued them; ``arrivals`` are ``(arrival_ns, key)`` in the order
    the client received them, all since the client connected (a run of equal images that began earlier
    would otherwise look as if it had lost its first images). A connection delivers one stream's updates in
    order and may drop an older update that had not gone out yet when a newer one replaced it, never
    reorder them, so the arrivals are an in-order subsequence of the sends. Each arrival is first placed in
    a run of equal images (the latest one with its key that keeps the order and was queued before it
    arrived). Within a run whose every send arrived, the k-th arrival is the k-th send; within a run that
    lost some, which ones arrived is unknown, and the arrivals go to the oldest sends that keep the order,
    so their latency is never understated. Sends queued after the last arrival are left out (the runs cover
    ``sends[:n]``): none of them can have carried an arrival, and whether they arrive later is not known when
    the client stops listening, so a run of equal images that went on after that does not look lossy.
    """
    if arrivals:
        last_ns = max(t for t, _key in arrivals)
        sends = sends[: bisect.bisect_right([s.sent_ns for s in sends], last_ns)]
    runs = _runs(sends)
    run_of = np.empty(len(sends), dtype=np.int64)
    for r, (start, stop) in enumerate(runs):
        run_of[start:stop] = r
    placed: list[list[int]] = [[] for _ in runs]  # arrival times per run, oldest first after the reversal
    unmatched: list[int] = []
    j = len(sends) - 1
    for arrival_ns, key in reversed(arrivals):
        i = j
        while i >= 0 and (sends[i].key != key or sends[i].sent_ns > arrival_ns):
            i -= 1
        if i < 0:
            unmatched.append(arrival_ns)  # leave the pointer where it was: the next arrival may still match
            continue
        placed[int(run_of[i])].append(arrival_ns)
        j = i - 1
    deliveries: list[Delivery] = []
    out_runs: list[Run] = []
    for (start, stop), times in zip(runs, placed, strict=True):
        times.reverse()
        run = Run(start, stop, len(times))
        k = start
        for t in times:  # in order; with every send arrived this is the k-th send for the k-th arrival
            while sends[k].sent_ns > t:
                k += 1
            deliveries.append(Delivery(sends[k], t, run.exact))
            k += 1
        out_runs.append(run)
    deliveries.sort(key=lambda d: d.arrival_ns)
    unmatched.reverse()
    return Matching(deliveries, out_runs, unmatched)


@dataclass(frozen=True)
class FrameWindow:
    """``frames`` samples of a source's grid, the first at ``first_ns`` (device clock), one per
    ``period_ns``; a sample belongs to it when its capture time lies in ``[lo_ns, hi_ns)`` (half a period
    either side of the grid, so a sample a little off its grid point is still counted once)."""

    first_ns: int
    period_ns: int
    frames: int

    @property
    def lo_ns(self) -> int:
        return self.first_ns - self.period_ns // 2

    @property
    def hi_ns(self) -> int:
        return self.lo_ns + self.frames * self.period_ns


def frame_window(grid_point_ns: int, period_ns: int, start_ns: int, end_ns: int) -> FrameWindow:
    """The source's grid points in ``[start_ns, end_ns]`` (device clock), the grid given by one sample's
    capture time ``grid_point_ns`` and the source's period."""
    if period_ns <= 0:
        raise ValueError(f"a source's period must be > 0 ns, got {period_ns}")
    first = grid_point_ns - ((grid_point_ns - start_ns) // period_ns) * period_ns  # the first one >= start_ns
    frames = max(0, (end_ns - first) // period_ns + 1)
    return FrameWindow(int(first), int(period_ns), int(frames))


def delivery_in_window(
    matching: Matching,
    sends: Sequence[SentImage],
    period_ns: int,
    device_window_ns: tuple[int, int],
    wall_ns_of: Callable[[int], int],
    made_ns_of: Callable[[int], int | None] | None = None,
    unchanged_device_ns: Sequence[int] = (),
) -> dict[str, Any]:
    """The samples of one stream captured in ``device_window_ns`` (device clock) and which reached the client.

    The window is the source's grid points in that span (:func:`frame_window`, the grid taken from the
    view's sends); ``wall_ns_of`` maps a device time to the host time at which a real-time source captures
    it (for a simulated rig: the pacing of its simulation, which restarts from the present when the
    simulation falls too far behind, so the wall time it lost is part of the span). A grid point counts as
    delivered when a sample captured within half a period of it arrived, once however many did; in a run of
    equal images that lost some, the losses count against the window's samples first, since which ones
    arrived is unknown. ``fps`` is the grid points delivered over the wall time the window's samples span:
    the source's rate when every sample arrives and the source keeps real time, and lower by every sample
    lost or skipped and by the wall time the source lost. Latency runs from capture on the host clock to
    arrival: ``made_ns_of`` gives when the source made the sample of a device time (a simulated sensor's
    publication), and without it (or for a time it does not know) the view's own reading stands in, the
    time it sent the sample less the sample's age on the device clock then, which a simulation that runs
    ahead in steps makes up to a step too early. ``p95_latency_from_schedule_ms`` runs from the real-time
    schedule instead, so it also holds how late a source that lagged captured.
    ``current_fps`` counts the same way the grid points whose image the client had: delivered, or a sample
    whose image equalled the one shown and so was not sent (``unchanged_device_ns``, capture times on the
    device clock).
    """
    lo_dev, hi_dev = device_window_ns
    inside = [s for s in sends if lo_dev <= s.capture_device_ns <= hi_dev]
    win = frame_window(inside[0].capture_device_ns if inside else lo_dev, period_ns, lo_dev, hi_dev)

    def in_window(s: SentImage) -> bool:
        return win.lo_ns <= s.capture_device_ns < win.hi_ns

    got = [d for d in matching.deliveries if in_window(d.sent)]
    slots = {(d.sent.capture_device_ns - win.lo_ns) // period_ns for d in got if d.exact}
    from_lossy = ambiguous_runs = 0
    for run in matching.runs:
        if run.exact:
            continue
        inside_run = sum(1 for i in range(run.start, run.stop) if in_window(sends[i]))
        outside_run = run.stop - run.start - inside_run
        from_lossy += max(0, run.arrived - outside_run)
        ambiguous_runs += int(inside_run > 0)
    delivered = min(win.frames, len(slots) + from_lossy)
    same = {(t - win.lo_ns) // period_ns for t in unchanged_device_ns if win.lo_ns <= t < win.hi_ns}
    current = min(win.frames, len(slots | same) + from_lossy)
    wall_ns = int(wall_ns_of(win.hi_ns) - wall_ns_of(win.lo_ns))
    wall_s = wall_ns / 1e9

    def captured_ns(s: SentImage) -> int:
        made = made_ns_of(s.capture_device_ns) if made_ns_of is not None else None
        return made if made is not None else s.capture_host_ns

    lat = [(d.arrival_ns - captured_ns(d.sent)) / 1e6 for d in got]
    # the same from the real-time schedule: adds how late a source that lagged captured the sample
    late = [(d.arrival_ns - wall_ns_of(d.sent.capture_device_ns)) / 1e6 for d in got]
    return {
        # from whole nanoseconds: 249 samples over 9.96 s read exactly 25.0, where dividing by the span in
        # seconds gives 24.999999999999996, below a 25 fps target
        "fps": delivered * 1e9 / wall_ns if wall_ns > 0 else 0.0,
        "period_ms": period_ns / 1e6,
        "frames_in_window": win.frames,
        "delivered_in_window": delivered,
        "delivered_fraction": delivered / win.frames if win.frames else None,
        "current_in_window": current,
        "current_fps": current * 1e9 / wall_ns if wall_ns > 0 else 0.0,
        # runs of equal images in the window of which some were lost (which ones is unknown)
        "ambiguous_runs": ambiguous_runs,
        "window_s": wall_s,
        "p50_latency_ms": float(np.percentile(lat, 50)) if lat else None,
        "p95_latency_ms": float(np.percentile(lat, 95)) if lat else None,
        "p95_latency_from_schedule_ms": float(np.percentile(late, 95)) if late else None,
    }
