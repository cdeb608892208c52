"""The types of the small adapter functions that plug the robotics library into the lab runtime.

The runtime never imports the recorder, the scripted experts or the policy runner directly; it calls the
three functions of :class:`app.services.default_adapters.RuntimeAdapters`. The defaults bind
``farm_core.recording`` (the multi-stream recorder), ``sim`` (scripted experts, the simulated tasks) and
``farm_core.eval`` via ``farm eval``'s library path (rollouts). Each is imported when first used, so the
server starts (and answers 503 with a message for the missing part) even where a part is not installed.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

from farm_core.rig import Rig

log = logging.getLogger(__name__)


class StopSignal(threading.Event):
    """Tells an activity to end. ``emergency()`` additionally runs the safety callbacks adapters registered
    (torque off in a task world the adapter owns, say) on the caller's thread, before setting the flag."""

    def __init__(self) -> None:
        super().__init__()
        self._safety: list[Callable[[], None]] = []
        self._lock = threading.Lock()
        self.emergency_at_ns: int | None = None

    def on_emergency(self, fn: Callable[[], None]) -> None:
        with self._lock:
            self._safety.append(fn)

    def emergency(self) -> None:
        self.emergency_at_ns = time.monotonic_ns()
        with self._lock:
            callbacks = list(self._safety)
        for fn in callbacks:
            try:
                fn()
            except Exception:
                log.exception("e-stop safety callback failed")
        self.set()


class RolloutNotStartedError(Exception):
    """Raised by a rollout function when the run stopped before its rollout began (the operator never said
    the scene was ready): the run ends as stopped and no rollout is reported."""


@dataclass(frozen=True)
class RecordingRequest:
    """What to record: episode ``episode_id`` of ``task`` into ``episode_dir``.

    ``operator`` ``"expert"`` drives the simulated rig with the task's scripted expert (seeded by ``seed``);
    any other operator is a person moving the hand-held gripper (or the viser gizmo in simulation).
    """

    episode_id: int
    episode_dir: Path
    task: str
    operator: str = "expert"
    seed: int | None = None
    metadata: dict[str, Any] = field(default_factory=dict)


@dataclass
class EpisodeFiles:
    """A finished episode on disk: ``path`` (episode folder), per-stream statistics, duration in seconds."""

    path: str | None
    stream_stats: dict[str, Any]
    duration_s: float | None
    incomplete: bool = False


class RecorderSession(Protocol):
    """One episode being recorded. Exactly one of save/discard/stop ends it."""

    def save(self) -> EpisodeFiles:
        """Close the episode and keep it (well under a second)."""
        ...

    def discard(self) -> None:
        """Close the episode and remove what was written."""
        ...

    def stop(self) -> EpisodeFiles:
        """Close the episode without confirming it (kept, marked incomplete)."""
        ...

    def live_stats(self) -> dict[str, Any]:
        """Per-stream counts, rates and dropped frames so far."""
        ...


@dataclass(frozen=True)
class RolloutRequest:
    """A deployment run: ``n_rollouts`` of ``policy`` (``checkpoint`` with ``checkpoint_path``, ``expert`` or
    ``expert-binary``) on ``task``, rollout i seeded with ``seed + i``, files under ``out_dir``; each rollout
    cut after ``max_duration_s`` of simulated time when given."""

    run_id: int
    task: str
    policy: str
    checkpoint_path: str | None
    n_rollouts: int
    seed: int
    out_dir: Path
    max_duration_s: float | None = None


@dataclass
class RolloutResult:
    """One finished rollout; ``force_trace_n`` is the estimated normal force (N, FEATS sign) per tactile
    frame; ``success`` is None where no automatic detector exists (real rig)."""

    index: int
    seed: int
    success: bool | None
    failure: str | None
    peak_force_n: float | None
    duration_s: float | None
    force_trace_n: list[float] = field(default_factory=list)
    w1_n: float | None = None
    path: str | None = None


RecorderFactory = Callable[[Rig, RecordingRequest, StopSignal], RecorderSession]
#: drives the rig as the operator until done or until the signal is set; returns a summary dict
OperatorFn = Callable[[Rig, RecordingRequest, RecorderSession, StopSignal], dict[str, Any]]
#: runs rollout ``index`` of the request until done or until the signal is set
RolloutFn = Callable[[Rig, RolloutRequest, int, StopSignal], RolloutResult]
#: raises (UnavailableError) when ``rig`` cannot run the request's rollouts, before the run starts
RolloutCheckFn = Callable[[Rig, RolloutRequest], None]
