"""A task's scripted expert demonstrating in simulation, paced to real time, episode after episode: the
scene a person watches while recording, for the benchmarks of what watches it."""

from __future__ import annotations

import bisect
import logging
import threading
import time
from collections.abc import Callable
from typing import Any

from farm_core.errors import DeviceError
from farm_core.eval.episode import EpisodeHook, EpisodeLoop
from sim.recording import disconnect_sensors, sim_recording_rig
from sim.rig import parse_sim_settings
from sim.tasks.env import EnvConfig, TaskEnv
from sim.tasks.registry import task_entry

log = logging.getLogger(__name__)

#: how far the demonstration may fall behind real time before its schedule restarts from the present and
#: the time counts as lost (s): beyond the latency target, a late sample is one a real-time sensor missed
DEMO_MAX_LAG_S = 0.1


class ExpertDemo:
    """A task's scripted expert demonstrating in its own simulated world, paced to real time, episode after
    episode (the scene a person watches while recording): ``rig`` (a :class:`sim.rig.SimRig` on that world)
    carries its camera, tactile sensor, pose tracker and gripper, as the expert recordings use them.

    The pacing is one schedule across episodes (a reset takes under a millisecond and the sim clock runs on);
    :meth:`wall_ns_of` gives the host time at which the schedule has a sample of sim time captured. When the
    simulation falls more than ``max_lag_s`` behind, the schedule restarts from the present and the lost
    wall time is added to ``behind_s``; a smaller lag is caught up, and shows in how late samples arrive
    against the schedule.
    """

    def __init__(
        self,
        task: str = "grape",
        camera_width: int = 848,
        camera_height: int = 480,
        seed: int = 0,
        max_lag_s: float = DEMO_MAX_LAG_S,
    ) -> None:
        entry = task_entry(task)
        self.env = TaskEnv(entry.make_task(), EnvConfig(render_images=False, tactile_grid=False))
        settings = parse_sim_settings({"camera_width": camera_width, "camera_height": camera_height})
        self.expert = entry.make_expert()
        self.seed = seed
        self.max_lag_s = max_lag_s
        self.episodes = 0
        #: physics stepped slower than real time by this much in all (s; a loaded machine)
        self.behind_s = 0.0
        #: (sim ns, host monotonic ns) from which the schedule runs, one per restart, oldest first
        self._anchors: list[tuple[int, int]] = []
        self._anchors_lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        #: what stopped the demonstration before close() (a failed render, a task error); None while it runs
        self.error: BaseException | None = None
        self.rig = sim_recording_rig(self.env, settings)
        self._published = self.env.world.log_publications()

    def start(self) -> ExpertDemo:
        """Start demonstrating on the demonstration's own thread; returns self."""
        self._thread = threading.Thread(target=self._run, name="expert-demo", daemon=True)
        self._thread.start()
        return self

    def wall_ns_of(self, sim_ns: int) -> int:
        """The host monotonic time (ns) at which the real-time schedule captures sim time ``sim_ns``."""
        with self._anchors_lock:
            anchors = list(self._anchors)
        if not anchors:
            raise RuntimeError("the demonstration has not started")
        i = max(0, bisect.bisect_right([a[0] for a in anchors], sim_ns) - 1)
        sim0, wall0 = anchors[i]
        return wall0 + (sim_ns - sim0)

    def published_ns_of(self, device: str) -> Callable[[int], int | None]:
        """A lookup of the host monotonic time (ns) at which the simulation made ``device``'s sample of a
        sim time (None for a time it made none at, or one older than its log), as the log stood when called."""
        times = {sim_ns: host_ns for name, sim_ns, host_ns in list(self._published) if name == device}
        return times.get

    def _anchor(self, sim_ns: int) -> tuple[int, int]:
        anchor = (sim_ns, time.monotonic_ns())
        with self._anchors_lock:
            self._anchors.append(anchor)
        return anchor

    def check(self) -> None:
        """Raise :class:`DeviceError` when the demonstration stopped on an error: the streams it feeds
        stopped with it, and a measurement of them would read as the view's fault."""
        if self.error is not None:
            raise DeviceError(f"the simulated demonstration stopped: {type(self.error).__name__}: {self.error}")

    def _run(self) -> None:
        try:
            self._demonstrate()
        except Exception as err:
            self.error = err
            log.exception("the simulated demonstration stopped")

    def _demonstrate(self) -> None:
        loop = EpisodeLoop(self.env, self.expert, [_RealTimePacing(self)], stop=self._stop)
        while not self._stop.is_set():
            loop.start(self.seed + self.episodes)
            loop.run()
            self.episodes += 1

    def close(self) -> None:
        """Stop the demonstration and free its simulated world and sensors."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=10.0)
        disconnect_sensors(self.rig)
        self.env.close()


class _RealTimePacing(EpisodeHook):
    """Holds the demonstration to real time after every step (see :class:`ExpertDemo`): one schedule
    across episodes, restarted from the present when the simulation falls too far behind."""

    def __init__(self, demo: ExpertDemo) -> None:
        self.demo = demo
        self.world = demo.env.world
        self.max_lag_ns = round(demo.max_lag_s * 1e9)
        self.sim0, self.wall0 = demo._anchor(self.world.now_ns())

    def after_step(self, obs: dict[str, Any], info: dict[str, Any]) -> None:
        demo, world = self.demo, self.world
        ahead_ns = (world.now_ns() - self.sim0) - (time.monotonic_ns() - self.wall0)
        if ahead_ns > 0:
            demo._stop.wait(ahead_ns / 1e9)
        elif ahead_ns < -self.max_lag_ns:  # cannot keep up: carry on from here
            demo.behind_s += -ahead_ns / 1e9
            self.sim0, self.wall0 = demo._anchor(world.now_ns())
