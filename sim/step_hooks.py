"""What runs around the simulated world's physics steps: the task hooks and the device publishers.

:class:`StepHooks` keeps them and runs the publishers that are due; the world calls it on its stepping
thread with its lock held.
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from sim.world import SimWorld

StepHook = Callable[["SimWorld"], None]
ResetHook = Callable[["SimWorld", np.random.Generator], None]
Publisher = Callable[[int], None]


@dataclass(frozen=True)
class HookHandle:
    """Returned by the ``add_*`` methods; pass to :meth:`SimWorld.remove_hook`."""

    kind: str
    ident: int


@dataclass
class _Publisher:
    name: str
    period_ns: int
    next_ns: int
    fn: Publisher
    started: bool = False


class StepHooks:
    """The pre-step, post-step and reset hooks and the publishers of one world, by handle."""

    def __init__(self) -> None:
        self.pre: dict[int, StepHook] = {}
        self.post: dict[int, StepHook] = {}
        self.reset: dict[int, ResetHook] = {}
        self._publishers: dict[int, _Publisher] = {}
        self._next_ident = 0
        self._publication_log: deque[tuple[str, int, int]] | None = None

    def _hooks(self, kind: str) -> dict[int, Any]:
        hooks: dict[str, dict[int, Any]] = {
            "pre": self.pre,
            "post": self.post,
            "reset": self.reset,
            "pub": self._publishers,
        }
        return hooks[kind]

    def add(self, kind: str, fn: StepHook | ResetHook) -> HookHandle:
        """Keep ``fn`` as a hook of ``kind`` ("pre", "post" or "reset")."""
        self._next_ident += 1
        self._hooks(kind)[self._next_ident] = fn
        return HookHandle(kind, self._next_ident)

    def add_publisher(self, rate_hz: float, fn: Publisher, name: str, now_ns: int) -> HookHandle:
        """Keep ``fn`` as a publisher due at ``now_ns`` and then every ``1/rate_hz`` of sim time."""
        self._next_ident += 1
        self._publishers[self._next_ident] = _Publisher(name, round(1e9 / rate_hz), now_ns, fn)
        return HookHandle("pub", self._next_ident)

    def remove(self, handle: HookHandle) -> None:
        """Drop a hook or publisher; unknown handles are ignored."""
        self._hooks(handle.kind).pop(handle.ident, None)

    def log_publications(self, maxlen: int) -> deque[tuple[str, int, int]]:
        """The log of ``(publisher name, sim ns, host monotonic ns)`` of the latest ``maxlen`` publications,
        kept from the first call on (later calls return the same log)."""
        if self._publication_log is None:
            self._publication_log = deque(maxlen=maxlen)
        return self._publication_log

    def next_due_ns(self) -> int | None:
        """When the next publisher is due (sim ns), or None without publishers."""
        return min((p.next_ns for p in self._publishers.values()), default=None)

    def restart_publishers(self, now_ns: int) -> None:
        """Make every publisher due at ``now_ns`` with a fresh cadence (after a reset)."""
        for p in self._publishers.values():
            p.next_ns = now_ns
            p.started = False

    def run_publishers(self, now: int) -> None:
        """Call every publisher that is due at sim time ``now`` (ns)."""
        for p in list(self._publishers.values()):
            if now >= p.next_ns:
                # keep a fixed cadence from the first sample; after a stall, restart it from now
                p.next_ns = p.next_ns + p.period_ns if p.started else now + p.period_ns
                if p.next_ns <= now:
                    p.next_ns = now + p.period_ns
                p.started = True
                p.fn(now)
                log = self._publication_log
                if log is not None:
                    log.append((p.name, now, time.monotonic_ns()))
