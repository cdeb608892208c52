"""Capture clocks. Every sample carries ``t_ns``: monotonic nanoseconds from a :class:`Clock`."""

from __future__ import annotations

import time
from typing import Protocol


class Clock(Protocol):
    """Source of monotonic capture time in nanoseconds."""

    def now_ns(self) -> int: ...


class MonotonicClock:
    """The wall-independent host clock, ``time.monotonic_ns()``."""

    def now_ns(self) -> int:
        return time.monotonic_ns()


NS_PER_S = 1_000_000_000


def s_to_ns(seconds: float) -> int:
    return round(seconds * NS_PER_S)


def ns_to_s(t_ns: int) -> float:
    return t_ns / NS_PER_S
