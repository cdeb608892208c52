"""Expert demonstrations recorded on the simulated hand-held rig (``farm record --operator expert``, the lab).

The task's world carries the hand-held recording rig (:func:`sim_recording_rig`: wrist camera, GelSight
twin with its tactile renderer, pose tracker, gripper motor state); the recorder runs in pump mode and
takes every sample after every physics step (nothing is missed, however fast the simulation runs); FEATS
force is estimated from the tactile frames and the grip width measured from the finger ArUco markers, both
while recording (:func:`derived_streams`). The expert's commanded action is recorded on
``/targets/expert``. :class:`ExpertRecording` is one such recorder with its expert, run through the episode
loop (:mod:`farm_core.eval.episode`); :func:`record_expert_demos` keeps the successful episodes of several
attempts.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from farm_core.errors import ConfigurationError, FarmError
from farm_core.eval.episode import EpisodeHook, EpisodeLimits, EpisodeLoop, EpisodeRun, StopFlag
from farm_core.recording import DerivedStream, EpisodeMeta, Recorder, RecorderConfig
from farm_core.recording.summary import episode_summary
from farm_core.rig import Rig, load_rig_config
from sim.devices import SimCamera, SimPose, SimTactile
from sim.rig import SimRig, SimRigSettings, default_tactile_renderer, parse_sim_settings, sim_world
from sim.scene_poses import SimScenePoses
from sim.tasks.env import EnvConfig, TaskEnv
from sim.tasks.registry import task_entry

log = logging.getLogger(__name__)


def sim_rig_settings(rig: str | Path) -> tuple[str, SimRigSettings]:
    """The name and ``[sim]`` settings of a simulated rig (``"sim"`` or a ``kind = 'sim'`` rig file)."""
    cfg = load_rig_config(rig)
    if cfg.kind != "sim":
        raise ConfigurationError("--operator expert needs the simulated rig (--rig sim or a kind = 'sim' rig file)")
    return cfg.name, parse_sim_settings(cfg.sim, cfg.name)


def sim_recording_rig(env: TaskEnv, settings: SimRigSettings) -> SimRig:
    """The hand-held recording rig (camera, tactile, pose, gripper) on ``env.world`` (devices connected)."""
    world = env.world
    renderer = default_tactile_renderer() if settings.tactile_renderer else None
    rig = SimRig(
        name="sim",
        clock=world,
        camera=SimCamera("sim.camera", world, settings.camera_width, settings.camera_height, settings.camera_rate_hz),
        tactile=SimTactile("sim.tactile", world, renderer=renderer, rate_hz=settings.tactile_rate_hz),
        pose=SimPose("sim.pose", world, rate_hz=settings.pose_rate_hz, noise_std_m=settings.pose_noise_std_m),
        gripper=env.gripper,
        is_sim=True,
        estop=world,
        scene=SimScenePoses(world),
        world=world,
        settings=settings,
    )
    rig.connect()
    return rig


def disconnect_sensors(rig: Rig) -> None:
    """Disconnect the rig's camera, tactile sensor and pose tracker (the gripper belongs to the task env)."""
    for dev in (rig.camera, rig.tactile, rig.pose):
        if dev is not None:
            dev.disconnect()


def derived_streams(
    rig: Rig, no_force: bool, no_width: bool, missing: list[str], feats_device: str | None = None
) -> list[DerivedStream]:
    """FEATS force (its estimator on ``feats_device``, None: farm_core's default) and ArUco width streams of
    a simulated rig where available; what is not is appended to ``missing``."""
    from farm_core.recording.derived import aruco_width_stream, feats_force_stream

    out: list[DerivedStream] = []
    if not no_force:
        try:
            out.append(feats_force_stream(sensor=rig.tactile, device=feats_device))
        except FarmError as err:
            missing.append(f"force: {err}")
    if not no_width and rig.camera is not None:
        try:
            from farm_core.calibration.aruco_width import ArucoWidthConfig, CameraIntrinsics

            world = sim_world(rig)
            w, h = rig.camera.resolution
            mc = world.config.model
            cfg = ArucoWidthConfig(
                intrinsics=CameraIntrinsics(*world.camera_intrinsics(w, h)),
                marker_size_m=mc.marker_size_m,
                width_offset_m=2 * mc.marker_offset_m,
            )
            out.append(aruco_width_stream(cfg))
        except (ImportError, AttributeError, FarmError) as err:
            missing.append(f"width: {err}")
    return out


class ExpertActionLog(EpisodeHook):
    """Records each commanded expert action on ``/targets/expert`` (pose 9, width m, force N) at sim time."""

    def __init__(self, recorder: Recorder, env: TaskEnv) -> None:
        self.recorder = recorder
        self.env = env

    def before_step(self, action: npt.NDArray[np.float64]) -> None:
        self.recorder.log_values(
            "expert",
            self.env.world.now_ns(),
            {"pose9": action[:9], "width_m": float(action[9]), "force_n": float(action[10])},
        )


class ExpertRecording:
    """A task's scripted expert in its own simulated world, recorded on the hand-held rig into ``root``.

    :meth:`start` resets the task (``seed``) and opens an episode, :meth:`run` lets the expert act until
    the task ends, ``stop`` is set or ``max_time_s`` of simulated time pass; then :meth:`save` or
    :meth:`discard` it. :meth:`close` frees the world, the rig and the recorder. ``missing`` lists the
    derived streams that could not be set up (``force``/``width``: set up FEATS force / ArUco width).
    """

    def __init__(
        self,
        task: str,
        root: str | Path,
        settings: SimRigSettings,
        force: bool = True,
        width: bool = True,
        stop: StopFlag | None = None,
        max_time_s: float | None = None,
    ) -> None:
        entry = task_entry(task)
        self.task = entry.name
        self.env = TaskEnv(entry.make_task(), EnvConfig(render_images=False, tactile_grid=False))
        self.missing: list[str] = []
        self._closers: list[Callable[[], Any]] = [self.env.close]
        try:
            self.rig = sim_recording_rig(self.env, settings)
            self._closers.insert(0, lambda: disconnect_sensors(self.rig))
            self.derived = derived_streams(self.rig, not force, not width, self.missing)
            self.recorder = Recorder(
                self.rig,
                root,
                RecorderConfig(required=("camera", "tactile", "pose"), record_arm=False),
                derived=self.derived,
                mode="pump",
            )
            self._closers.insert(0, self.recorder.stop)
            hook = self.env.world.add_post_step_hook(self._pump)
            self._closers.insert(0, lambda: self.env.world.remove_hook(hook))
            self.expert = entry.make_expert()
            limits = EpisodeLimits(max_time_s=max_time_s)
            hooks = [ExpertActionLog(self.recorder, self.env)]
            self.loop = EpisodeLoop(self.env, self.expert, hooks, limits, stop)
        except BaseException:
            self.close()
            raise

    def _pump(self, _world: object) -> None:
        self.recorder.pump()

    def start(
        self, seed: int | None, operator: str, notes: Mapping[str, Any] | None = None, episode_id: str | None = None
    ) -> EpisodeMeta:
        """Reset the task and its expert, then open the episode (notes: ``seed``, ``expert`` and ``notes``)."""
        self.loop.start(seed)
        return self.recorder.start(
            task=self.task,
            operator=operator,
            notes={"seed": seed, "expert": self.expert.name, **(notes or {})},
            episode_id=episode_id,
        )

    def run(self, stop: StopFlag | None = None) -> EpisodeRun:
        """Let the expert act until the episode ends (see the class docstring); ``stop`` replaces the
        stop signal given at construction."""
        if stop is not None:
            self.loop.stop = stop
        return self.loop.run()

    def save(self, notes: Mapping[str, Any] | None = None) -> EpisodeMeta:
        return self.recorder.save(notes=notes)

    def discard(self) -> None:
        self.recorder.discard()

    @property
    def recording(self) -> bool:
        """An episode is open."""
        return self.recorder.recording

    def close(self) -> None:
        """Stop the recorder (an episode still open is saved, never silently lost: :meth:`discard` it
        first to drop it), disconnect the rig, free the world."""
        for fn in self._closers:
            try:
                fn()
            except Exception:
                log.exception("closing the expert recording failed")
        self._closers = []


@dataclass(frozen=True)
class ExpertDemoPlan:
    """What :func:`record_expert_demos` records: ``episodes`` kept episodes of ``task`` from seeds
    ``seed, seed + 1, ...`` in at most ``max_attempts`` attempts (default 2 x episodes + 2), each cut after
    ``max_seconds`` of simulated time (a cut episode is not a success); failed ones are kept with
    ``keep_failed``. ``force``/``width``: derive FEATS force / the ArUco width while recording."""

    task: str
    episodes: int
    seed: int = 0
    operator: str = "expert"
    keep_failed: bool = False
    max_seconds: float | None = None
    max_attempts: int | None = None
    force: bool = True
    width: bool = True

    @property
    def attempts(self) -> int:
        return self.max_attempts or (2 * self.episodes + 2)


def _record_attempt(
    recording: ExpertRecording, plan: ExpertDemoPlan, seed: int, progress: Callable[[str], None]
) -> dict[str, Any] | None:
    """One expert attempt from ``seed``: the kept episode's summary, or None when it was discarded."""
    recording.start(seed, plan.operator)
    ep = recording.run()
    info = ep.info
    outcome = {
        "success": bool(info.get("success")) and not ep.timed_out,
        "failure": "cut" if ep.timed_out else info.get("failure"),
        "seed": seed,
    }
    if not (outcome["success"] or plan.keep_failed):
        recording.discard()
        progress(f"seed {seed}: expert failed ({outcome['failure']}); episode discarded")
        return None
    s0 = time.perf_counter()
    meta = recording.save(notes=outcome)
    save_ms = (time.perf_counter() - s0) * 1e3
    progress(
        f"{meta.episode_id}: seed {seed} {'success' if outcome['success'] else outcome['failure']}, "
        f"{meta.duration_s:.1f} s sim in {ep.wall_s:.1f} s, saved in {save_ms:.0f} ms"
    )
    return episode_summary(meta, save_ms)


def record_expert_demos(
    plan: ExpertDemoPlan,
    out: str | Path,
    settings: SimRigSettings,
    rig_name: str = "sim",
    progress: Callable[[str], None] = lambda _line: None,
) -> dict[str, Any]:
    """Record ``plan`` into ``out`` (see :class:`ExpertDemoPlan`); the run's summary (episodes kept,
    successes, discarded attempts, each kept episode's summary and what could not be recorded)."""
    recording = ExpertRecording(
        plan.task, out, settings, force=plan.force, width=plan.width, max_time_s=plan.max_seconds
    )
    missing = recording.missing
    if recording.rig.tactile is not None and getattr(recording.rig.tactile, "renderer", None) is None:
        missing.insert(0, "tactile images: no tactile renderer (sim.tactile.render) — frames carry only the grid")
    kept: list[dict[str, Any]] = []
    discarded = 0
    try:
        for attempt in range(plan.attempts):
            if len(kept) >= plan.episodes:
                break
            summary = _record_attempt(recording, plan, plan.seed + attempt, progress)
            if summary is None:
                discarded += 1
            else:
                kept.append(summary)
    finally:
        if recording.recording:
            recording.discard()
        recording.close()
    return {
        "out": str(out),
        "rig": rig_name,
        "task": plan.task,
        "operator": plan.operator,
        "requested": plan.episodes,
        "n_episodes": len(kept),
        "n_success": sum(1 for e in kept if e.get("success")),
        "discarded": discarded,
        "episodes": kept,
        "missing": missing,
    }
