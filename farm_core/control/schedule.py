"""The runner's action schedule: the timestamped actions of the current chunk (see :mod:`farm_core.control.runner`)."""

from __future__ import annotations

import threading
from collections import deque
from dataclasses import dataclass

import numpy as np

from farm_core.clock import s_to_ns
from farm_core.errors import ConfigurationError


@dataclass
class LoadReport:
    kept: int
    dropped: int


@dataclass(frozen=True, slots=True)
class ScheduledAction:
    """An action with its time, its row in its chunk and the chunk's number (0, 1, ...)."""

    t_ns: int
    index: int
    chunk_id: int
    action: np.ndarray


class ActionSchedule:
    """Timestamped actions of the current chunk; thread-safe.

    Slot of an action at time ``t``: ``[t - dt/2, t + dt/2)``.
    """

    def __init__(self, dt_s: float) -> None:
        if dt_s <= 0:
            raise ConfigurationError("action dt must be > 0")
        self.dt_ns = s_to_ns(dt_s)
        self._lock = threading.Lock()
        self._queue: deque[ScheduledAction] = deque()
        self.dropped_on_load = 0
        self.dropped_on_tick = 0
        self.chunks = 0

    def load(
        self, t_obs_ns: int, chunk: np.ndarray, now_ns: int, n_steps: int, offset_steps: int = 0, latency_ns: int = 0
    ) -> LoadReport:
        """Replace the schedule with the first ``n_steps`` actions of ``chunk``; drop those already due.

        Action ``k`` gets time ``t_obs_ns + (k + offset_steps) * dt``; actions with a time before
        ``now_ns + latency_ns`` are dropped.
        """
        rows = np.asarray(chunk)[:n_steps]
        horizon = now_ns + latency_ns
        with self._lock:
            cid = self.chunks
            items = [
                ScheduledAction(t_obs_ns + (k + offset_steps) * self.dt_ns, k, cid, rows[k])
                for k in range(rows.shape[0])
            ]
            self._queue = deque(a for a in items if a.t_ns >= horizon)
            dropped = len(items) - len(self._queue)
            self.dropped_on_load += dropped
            self.chunks += 1
            return LoadReport(len(self._queue), dropped)

    def pop_due(self, now_ns: int) -> ScheduledAction | None:
        """The action whose slot contains ``now_ns`` (removed), after dropping those whose slot passed."""
        half = self.dt_ns // 2
        with self._lock:
            while self._queue and self._queue[0].t_ns + half <= now_ns:
                self._queue.popleft()
                self.dropped_on_tick += 1
            if self._queue and self._queue[0].t_ns - half <= now_ns:
                return self._queue.popleft()
            return None

    def remaining(self) -> int:
        with self._lock:
            return len(self._queue)

    def last_time_ns(self) -> int | None:
        """Time of the last scheduled action, None when empty."""
        with self._lock:
            return self._queue[-1].t_ns if self._queue else None

    @property
    def dropped(self) -> int:
        return self.dropped_on_load + self.dropped_on_tick
