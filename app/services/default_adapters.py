"""The default adapters: ``farm_core.recording`` for episodes, the ``sim`` tasks and scripted experts for
operator ``expert`` and for expert rollouts, ``farm_core.eval`` for rollout records.

* A person's episode (any operator but ``expert``) records the runtime's own rig with the threaded
  :class:`~farm_core.recording.Recorder` while the person moves the gripper; on a hardware rig it derives
  the FEATS force of every tactile frame while recording (a ``farm`` or ``force-aware`` dataset needs it).
* An ``expert`` episode (simulation only) does what ``farm record --operator expert`` does
  (:class:`sim.recording.ExpertRecording`): the task's world carries the hand-held recording rig, the
  recorder is pumped after every physics step, and the scripted expert drives it until the task ends;
  FEATS force and the ArUco width are derived while recording. The e-stop turns that world's gripper
  torque off and ends the expert at once.
* A rollout of ``expert``/``expert-binary`` runs the scripted expert in a fresh task world through the
  episode loop (:mod:`farm_core.eval.episode`); a rollout of a checkpoint runs ``farm eval``'s library
  path (:func:`sim.evaluation.evaluate_checkpoint`).
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from app.services.activities import (
    EpisodeFiles,
    OperatorFn,
    RecorderFactory,
    RecorderSession,
    RecordingRequest,
    RolloutCheckFn,
    RolloutFn,
    RolloutRequest,
    RolloutResult,
    StopSignal,
)
from app.services.errors import UnavailableError
from farm_core.errors import FarmError
from farm_core.eval.episode import EpisodeHook, EpisodeLimits, run_episode
from farm_core.eval.records import RolloutRecord
from farm_core.policy.preload import preload_policy_stack
from farm_core.recording import DerivedStream, EpisodeMeta, Recorder, RecorderConfig, scan_episodes
from farm_core.recording.derived import feats_force_stream
from farm_core.rig import Rig
from sim.evaluation import evaluate_checkpoint
from sim.recording import ExpertRecording
from sim.rig import SimRig, parse_sim_settings
from sim.tasks.env import EnvConfig, TaskEnv
from sim.tasks.registry import EXPERT_POLICIES, make_expert, task_entry

log = logging.getLogger(__name__)

#: simulated seconds an expert episode may last before it is cut (the task normally ends it earlier)
EXPERT_MAX_SIM_S = 60.0


def _files(meta: EpisodeMeta, folder: Path, incomplete: bool = False) -> EpisodeFiles:
    streams = {k: vars(v) for k, v in meta.streams.items()}
    stats = {"streams": streams, "status": meta.status, "notes": dict(meta.notes), "episode_id": meta.episode_id}
    if meta.error:
        stats["error"] = meta.error
    return EpisodeFiles(path=str(folder), stream_stats=stats, duration_s=float(meta.duration_s), incomplete=incomplete)


class RecorderEpisode:
    """One episode of a :class:`farm_core.recording.Recorder` (see :class:`RecorderSession`)."""

    def __init__(self, recorder: Recorder, folder: Path, on_close: list[Callable[[], Any]] | None = None) -> None:
        self.recorder = recorder
        self.folder = folder
        self._on_close = on_close or []

    def save(self) -> EpisodeFiles:
        try:
            meta = self.recorder.save()
        finally:
            self._close()
        return _files(meta, self.folder)

    def discard(self) -> None:
        try:
            self.recorder.discard()
        finally:
            self._close()

    def stop(self) -> EpisodeFiles:
        try:
            meta = self.recorder.save(notes={"ended": "stopped before it was confirmed"})
        finally:
            self._close()
        return _files(meta, self.folder, incomplete=True)

    def live_stats(self) -> dict[str, Any]:
        ep = getattr(self.recorder, "_ep", None)
        logs = getattr(ep, "logs", None) or {}
        out: dict[str, Any] = {}
        for name, lg in list(logs.items()):
            t = list(getattr(lg, "t_ns", []))
            rate = (len(t) - 1) / ((t[-1] - t[0]) / 1e9) if len(t) > 1 and t[-1] > t[0] else 0.0
            out[name] = {"count": len(t), "rate_hz": round(rate, 2), "overflow": getattr(lg, "overflow", 0)}
        return out

    def _close(self) -> None:
        for fn in self._on_close:
            try:
                fn()
            except Exception:
                log.exception("closing the episode's resources failed")
        self._on_close = []


class ExpertEpisode(RecorderEpisode):
    """An expert demonstration in the task's own simulated world (see the module docstring)."""

    def __init__(self, rig: Rig, request: RecordingRequest, stop: StopSignal) -> None:
        settings = rig.settings if isinstance(rig, SimRig) else parse_sim_settings({})
        self.recording = ExpertRecording(
            request.task, request.episode_dir.parent, settings, stop=stop, max_time_s=EXPERT_MAX_SIM_S
        )
        try:
            self.recording.start(
                request.seed,
                request.operator,
                notes={"missing": self.recording.missing, **request.metadata},
                episode_id=request.episode_dir.name,
            )
        except BaseException:
            self.recording.close()
            raise
        super().__init__(self.recording.recorder, request.episode_dir, [self.recording.close])
        stop.on_emergency(self._make_safe)

    def _make_safe(self) -> None:
        self.recording.env.gripper.set_torque(False)

    def drive(self, stop: StopSignal) -> dict[str, Any]:
        """Run the expert until the task ends, ``stop`` is set or :data:`EXPERT_MAX_SIM_S` pass."""
        ep = self.recording.run(stop)
        return {
            "finished": ep.done,
            "success": bool(ep.info.get("success")) if ep.done else None,
            "failure": ep.info.get("failure"),
            "sim_time_s": float(ep.info.get("time_s", 0.0)),
            "wall_s": round(ep.wall_s, 3),
            "stopped": stop.is_set(),
        }


def default_recorder(rig: Rig, request: RecordingRequest, stop: StopSignal) -> RecorderSession:
    """An expert episode on the simulated task world, or a person's episode on the runtime's rig."""
    if request.operator == "expert":
        if not rig.is_sim:
            raise UnavailableError("operator 'expert' needs the simulated rig; on a real rig a person demonstrates")
        return ExpertEpisode(rig, request, stop)
    recorder = Recorder(rig, request.episode_dir.parent, RecorderConfig(), derived=person_derived_streams(rig))
    try:
        recorder.start(
            task=request.task,
            operator=request.operator,
            notes=dict(request.metadata),
            episode_id=request.episode_dir.name,
        )
    except BaseException:
        recorder.stop()
        raise
    return RecorderEpisode(recorder, request.episode_dir, [recorder.stop])


def person_derived_streams(rig: Rig) -> list[DerivedStream]:
    """The streams derived while a person records a hardware ``rig``: the FEATS force of its tactile frames
    (with the sensor's own marker reference). An estimator that cannot load leaves the episode without force
    (logged): the episode is still worth keeping, for the tactile-aware and vision-only variants. On the
    simulated rig a person's episode is a rehearsal of the hand controls and derives nothing; its datasets
    come from the scripted expert's episodes, which carry the force."""
    if rig.tactile is None or rig.is_sim:
        return []
    try:
        return [feats_force_stream(sensor=rig.tactile)]
    except FarmError as err:
        log.warning("recording without FEATS force: %s", err)
        return []


def default_operator(rig: Rig, request: RecordingRequest, session: RecorderSession, stop: StopSignal) -> dict[str, Any]:
    """Drive an expert episode; a person's episode needs no driving."""
    drive = getattr(session, "drive", None)
    if drive is None:
        return {}
    result: dict[str, Any] = drive(stop)
    return result


class _ForceZTrace(EpisodeHook):
    """The pad's normal force (N, FEATS sign) of every observation of an episode."""

    def __init__(self) -> None:
        self.trace: list[float] = []

    def on_reset(self, obs: dict[str, Any], info: dict[str, Any]) -> None:
        self.trace = [float(obs["force_z_n"])]

    def after_step(self, obs: dict[str, Any], info: dict[str, Any]) -> None:
        self.trace.append(float(obs["force_z_n"]))


def _expert_rollout(request: RolloutRequest, index: int, stop: StopSignal) -> RolloutResult:
    binary = request.policy == "expert-binary"
    task = task_entry(request.task).make_task()
    env = TaskEnv(task, EnvConfig(render_images=False, tactile_grid=False, scheme="binary" if binary else "dual"))
    try:
        stop.on_emergency(lambda: env.gripper.set_torque(False))
        seed = request.seed + index
        forces = _ForceZTrace()
        limits = EpisodeLimits(max_time_s=request.max_duration_s)
        ep = run_episode(env, make_expert(request.task, binary=binary), seed, [forces], limits, stop)
        trace = forces.trace
        success = bool(ep.info.get("success")) if ep.done else False
        failure = (
            None if success else (ep.info.get("failure") if ep.done else ("stopped" if stop.is_set() else "timeout"))
        )
        return RolloutResult(
            index=index,
            seed=seed,
            success=success,
            failure=failure,
            peak_force_n=float(np.min(trace)) if trace else None,
            duration_s=float(ep.info.get("time_s", 0.0)),
            force_trace_n=trace,
        )
    finally:
        env.close()


def _checkpoint_rollout(request: RolloutRequest, index: int, stop: StopSignal) -> RolloutResult:
    """One rollout of a checkpoint through ``farm eval``'s library path (policy, observation adapter and
    the variant's gripper scheme exactly as ``farm eval`` runs them); the stop signal ends the run after
    this rollout (the rollout runs in its own simulated world, faster than real time)."""
    if request.checkpoint_path is None:
        raise UnavailableError("the run has no checkpoint")
    records: list[RolloutRecord] = []
    seed = request.seed + index
    result = evaluate_checkpoint(
        request.checkpoint_path,
        request.task,
        1,
        seed,
        out=request.out_dir / f"rollout-{index:03d}",
        max_duration_s=request.max_duration_s,
        plots=False,
        on_rollout=records.append,
    )
    if not records:
        raise UnavailableError("the evaluation returned no rollout")
    rec = records[-1]
    return RolloutResult(
        index=index,
        seed=seed,
        success=bool(rec.success),
        failure=rec.failure,
        peak_force_n=float(rec.peak_force_n),
        duration_s=float(rec.duration_s),
        force_trace_n=[float(x) for x in rec.force_n],
        w1_n=result.w1_n,
        path=str(request.out_dir / f"rollout-{index:03d}"),
    )


def default_rollout_check(rig: Rig, request: RolloutRequest) -> None:
    """What :func:`default_rollout` needs, checked before a run starts: on a hardware rig what
    :func:`app.services.hardware_deployment.check_hardware_rollout` checks; in simulation the run's
    checkpoint folder (policy ``checkpoint``) still on disk."""
    if not rig.is_sim:
        from app.services.hardware_deployment import check_hardware_rollout

        check_hardware_rollout(rig, request)  # a hardware rig: the operator-paced runs of that module
        return
    expert = request.policy in EXPERT_POLICIES
    if not expert and (request.checkpoint_path is None or not Path(request.checkpoint_path).is_dir()):
        raise UnavailableError(
            f"the run's checkpoint folder {request.checkpoint_path} is not there (moved or deleted?): "
            "register it again and create a new run"
        )


def default_rollout(rig: Rig, request: RolloutRequest, index: int, stop: StopSignal) -> RolloutResult:
    """One rollout of the run's policy (simulation: in a fresh task world with automatic success; a hardware
    rig: on the rig, paced by the operator, see :mod:`app.services.hardware_deployment`)."""
    default_rollout_check(rig, request)
    if not rig.is_sim:
        from app.services.hardware_deployment import hardware_rollout

        return hardware_rollout(rig, request, index, stop)
    try:
        if request.policy in EXPERT_POLICIES:
            return _expert_rollout(request, index, stop)
        return _checkpoint_rollout(request, index, stop)
    except FarmError:
        raise


def repair_interrupted_episode(folder: Path) -> EpisodeFiles | None:
    """After a crash: mark the episode at ``folder`` incomplete on disk (statistics recomputed from the
    readable part of its MCAP file, which is never modified) and return what is there; None without files."""
    if not (folder / "episode.json").is_file():
        return None
    for meta in scan_episodes(folder.parent, repair=True):
        if meta.episode_id == folder.name:
            return _files(meta, folder, incomplete=True)
    return None


def preload_sensor_estimator(tactile: Any) -> None:
    """Build the shared FEATS estimator registered to ``tactile``'s own marker reference (a connected
    rig's tactile sensor) when it has one, so that no episode start waits for it either."""
    reference = getattr(tactile, "marker_reference", None)
    if reference is None:
        return
    try:
        from farm_core.force.estimator import SIM_WEIGHTS
        from farm_core.force.pipeline import TactileForcePipeline

        if SIM_WEIGHTS.is_file():
            TactileForcePipeline.for_sensor(tactile)
    except Exception as err:  # the recorder reports a missing estimator itself when it needs one
        log.warning("FEATS estimator for the sensor's marker reference not preloaded: %s", err)


def preload_server_stack() -> None:
    """Import torch and diffusers now (:func:`~farm_core.policy.preload.preload_policy_stack`), and build
    the shared FEATS estimator. Deployment runs load them in a worker thread; doing that for the first
    time while the simulated rig renders through Mesa's EGL crashes the process (triton's and Mesa's LLVM
    collide), so the server loads them before the rig starts. The estimator's backend takes seconds to
    build; built here, no episode start waits for it (a sensor with its own marker reference:
    :func:`preload_sensor_estimator` once the rig is up)."""
    preload_policy_stack()
    try:
        from farm_core.force.estimator import SIM_WEIGHTS, shared_estimator

        if SIM_WEIGHTS.is_file():
            shared_estimator(SIM_WEIGHTS)
    except Exception as err:  # the recorder reports a missing estimator itself when it needs one
        log.warning("FEATS estimator not preloaded: %s", err)


@dataclass
class RuntimeAdapters:
    """The three plug points of the lab runtime."""

    recorder: RecorderFactory = default_recorder
    operator: OperatorFn = default_operator
    rollout: RolloutFn = default_rollout
    rollout_check: RolloutCheckFn = default_rollout_check
