"""Which image updates of a live-view stream reached a client, when, and at what rate.

The view records every update it queues (:class:`app.live.view.SentImage`: when, the sample's capture time
on the host and on the device clock, and a key of the encoded image); a client records when each update
arrived and the key of the image it carried. :func:`match_arrivals` pairs the two, so every received image
is traced to the sample it shows. :func:`delivery_in_window` then counts, on the source's own frame grid,
which of the samples captured in a window reached the client, and reads the rate over the wall time those
samples span: a source at R Hz whose every sample arrives reads exactly R, with no rounding by where the
window happens to start.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from app.live.view import SentImage


@dataclass(frozen=True)
class Delivery:
    """One received image update and the sample it showed (ns; host monotonic unless named device)."""

    sent: SentImage
    arrival_ns: int


def match_arrivals(sends: Sequence[SentImage], arrivals: Sequence[tuple[int, int]]) -> tuple[list[Delivery], int]:
    """Pair received updates with the sends they carried.

    ``sends`` are in the order the view queued them; ``arrivals`` are ``(arrival_ns, key)`` in the order the
    client received them. A connection delivers one stream's updates in order and may drop an older update
    that had not gone out yet when a newer one replaced it, never reorder them, so the arrivals are an
    in-order subsequence of the sends. Each arrival is matched to a send with its key, queued before it
    arrived; among equal images (equal keys) the latest send that keeps the order, so a repeated image is
    never attributed to a sample older than it can be. Returns the deliveries, oldest first, and the number
    of arrivals no recorded send explains (sent before the view's record begins).
    """
    out: list[Delivery] = []
    unmatched = 0
    j = len(sends) - 1
    for arrival_ns, key in reversed(arrivals):
        i = j
        while i >= 0 and (sends[i].key != key or sends[i].sent_ns > arrival_ns):
            i -= 1
        if i < 0:
            unmatched += 1  # leave the pointer where it was: the next arrival may still match
            continue
        out.append(Delivery(sends[i], arrival_ns))
        j = i - 1
    out.reverse()
    return out, unmatched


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
    deliveries: Sequence[Delivery],
    sends: Sequence[SentImage],
    period_ns: int,
    device_window_ns: tuple[int, int],
    wall_ns_of: Callable[[int], int],
) -> dict[str, Any]:
    """The samples of one stream captured in ``device_window_ns`` (device clock) and which reached the client.

    The window is the source's grid points in that span (:func:`frame_window`, the grid taken from the
    view's sends); ``wall_ns_of`` maps a device time to the host time at which a real-time source captures
    it (for a simulated rig: the pacing of its simulation, which falls behind the wall clock when the machine
    cannot keep up). ``fps`` is the samples delivered over the wall time the window's samples span, so it
    is the source's rate when every sample arrives and the source keeps real time, and lower by every
    sample lost or skipped and by every second the source fell behind. Latency runs from capture on the
    host clock (the time the view sent it, less the sample's age on the device clock then) to arrival;
    ``p95_latency_from_schedule_ms`` runs from the real-time schedule instead, so it also holds how late a
    source that fell behind captured.
    """
    lo_dev, hi_dev = device_window_ns
    inside = [s for s in sends if lo_dev <= s.capture_device_ns <= hi_dev]
    win = frame_window(inside[0].capture_device_ns if inside else lo_dev, period_ns, lo_dev, hi_dev)
    got = {d.sent.capture_device_ns: d for d in deliveries if win.lo_ns <= d.sent.capture_device_ns < win.hi_ns}
    wall_s = (wall_ns_of(win.hi_ns) - wall_ns_of(win.lo_ns)) / 1e9
    lat = [(d.arrival_ns - d.sent.capture_host_ns) / 1e6 for d in got.values()]
    # the same from the real-time schedule: adds how late a source that fell behind captured the sample
    late = [(d.arrival_ns - wall_ns_of(d.sent.capture_device_ns)) / 1e6 for d in got.values()]
    return {
        "fps": len(got) / wall_s if wall_s > 0 else 0.0,
        "period_ms": period_ns / 1e6,
        "frames_in_window": win.frames,
        "delivered_in_window": len(got),
        "delivered_fraction": len(got) / win.frames if win.frames else None,
        "window_s": wall_s,
        "p50_latency_ms": float(np.percentile(lat, 50)) if lat else None,
        "p95_latency_ms": float(np.percentile(lat, 95)) if lat else None,
        "p95_latency_from_schedule_ms": float(np.percentile(late, 95)) if late else None,
    }
