"""The default adapters: ``farm_core.recording`` for episodes, the ``sim`` tasks and scripted experts for
operator ``expert`` and for expert rollouts, ``farm_core.eval`` for rollout records.

* A person's episode (any operator but ``expert``) records the runtime's own rig with the threaded
  :class:`~farm_core.recording.Recorder` while the person moves the gripper.
* An ``expert`` episode (simulation only) does what ``farm record --operator expert`` does: the task's
  world carries the hand-held recording rig, the recorder is pumped after every physics step, and the
  scripted expert drives it until the task ends; FEATS force and the ArUco width are derived while
  recording. The e-stop turns that world's gripper torque off and ends the expert at once.
* A rollout of ``expert``/``expert-binary`` runs the scripted expert in a fresh task world; a rollout of a
  checkpoint runs the policy through ``farm_core.eval.run_rollout`` with the loader the ``eval`` command
  provides (``app.cli.commands.eval.load_chunk_policy``).

Each part is imported when first used; a missing part raises :class:`UnavailableError` (HTTP 503).
"""

from __future__ import annotations

import importlib
import logging
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from app.services.adapters import (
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
from farm_core.rig import Rig

log = logging.getLogger(__name__)

#: simulated seconds an expert episode may last before it is cut (the task normally ends it earlier)
EXPERT_MAX_SIM_S = 60.0


def _import(module: str, what: str) -> Any:
    try:
        return importlib.import_module(module)
    except ModuleNotFoundError as err:
        raise UnavailableError(f"{what} is not available ({module} cannot be imported: {err})") from err


def _files(meta: Any, folder: Path, incomplete: bool = False) -> EpisodeFiles:
    streams = {k: (v.__dict__ if hasattr(v, "__dict__") else dict(v)) for k, v in meta.streams.items()}
    stats = {"streams": streams, "status": meta.status, "notes": dict(meta.notes), "episode_id": meta.episode_id}
    if meta.error:
        stats["error"] = meta.error
    return EpisodeFiles(path=str(folder), stream_stats=stats, duration_s=float(meta.duration_s), incomplete=incomplete)


class RecorderEpisode:
    """One episode of a :class:`farm_core.recording.Recorder` (see :class:`RecorderSession`)."""

    def __init__(self, recorder: Any, folder: Path, on_close: list[Any] | None = None) -> None:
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
        rec_mod = _import("farm_core.recording", "the episode recorder")
        record_cli = _import("app.cli.commands.record", "the simulated recording rig")
        env_mod = _import("sim.tasks.env", "the simulated tasks")
        sim_rig = _import("sim.rig", "the simulated rig")
        task_cls, expert_cls = record_cli.find_task_and_expert(request.task)
        settings = rig.extras.get("settings") or sim_rig.parse_sim_settings({})
        env = env_mod.TaskEnv(task_cls(), env_mod.EnvConfig(render_images=False, tactile_grid=False))
        closers: list[Any] = [env.close]
        try:
            rec_rig = record_cli.sim_recording_rig(env, settings)
            closers.insert(0, lambda: [d.disconnect() for d in (rec_rig.camera, rec_rig.tactile, rec_rig.pose) if d])
            missing: list[str] = []
            derived = record_cli.derived_streams(rec_rig, False, False, missing)
            recorder = rec_mod.Recorder(
                rec_rig,
                request.episode_dir.parent,
                rec_mod.RecorderConfig(required=("camera", "tactile", "pose"), record_arm=False),
                derived=derived,
                mode="pump",
            )
            hook = env.world.add_post_step_hook(lambda _w: recorder.pump())
            closers.insert(0, recorder.stop)
            closers.insert(0, lambda: env.world.remove_hook(hook))
            self.env, self.expert = env, expert_cls()
            self.obs, self.info = env.reset(seed=request.seed)
            self.expert.reset(env, self.obs)
            recorder.start(
                task=request.task,
                operator=request.operator,
                notes={"seed": request.seed, "expert": self.expert.name, "missing": missing, **request.metadata},
                episode_id=request.episode_dir.name,
            )
        except BaseException:
            for fn in closers:
                try:
                    fn()
                except Exception:
                    log.exception("cleanup after a failed start")
            raise
        super().__init__(recorder, request.episode_dir, closers)
        stop.on_emergency(self._make_safe)

    def _make_safe(self) -> None:
        self.env.gripper.set_torque(False)

    def drive(self, stop: StopSignal) -> dict[str, Any]:
        """Run the expert until the task ends, ``stop`` is set or :data:`EXPERT_MAX_SIM_S` pass."""
        world = self.env.world
        obs, info = self.obs, self.info
        done = False
        t0 = time.perf_counter()
        while not done and not stop.is_set() and float(info.get("time_s", 0.0)) < EXPERT_MAX_SIM_S:
            action = self.expert.act(obs, info)
            self.recorder.log_values(
                "expert",
                world.now_ns(),
                {"pose9": action[:9], "width_m": float(action[9]), "force_n": float(action[10])},
            )
            obs, _r, terminated, truncated, info = self.env.step(action)
            done = bool(terminated or truncated)
        return {
            "finished": done,
            "success": bool(info.get("success")) if done else None,
            "failure": info.get("failure"),
            "sim_time_s": float(info.get("time_s", 0.0)),
            "wall_s": round(time.perf_counter() - t0, 3),
            "stopped": stop.is_set(),
        }


def default_recorder(rig: Rig, request: RecordingRequest, stop: StopSignal) -> RecorderSession:
    """An expert episode on the simulated task world, or a person's episode on the runtime's rig."""
    if request.operator == "expert":
        if not rig.is_sim:
            raise UnavailableError("operator 'expert' needs the simulated rig; on a real rig a person demonstrates")
        return ExpertEpisode(rig, request, stop)
    rec_mod = _import("farm_core.recording", "the episode recorder")
    recorder = rec_mod.Recorder(rig, request.episode_dir.parent, rec_mod.RecorderConfig())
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


def default_operator(rig: Rig, request: RecordingRequest, session: RecorderSession, stop: StopSignal) -> dict[str, Any]:
    """Drive an expert episode; a person's episode needs no driving."""
    drive = getattr(session, "drive", None)
    if drive is None:
        return {}
    result: dict[str, Any] = drive(stop)
    return result


def _expert_rollout(request: RolloutRequest, index: int, stop: StopSignal) -> RolloutResult:
    record_cli = _import("app.cli.commands.record", "the simulated tasks")
    env_mod = _import("sim.tasks.env", "the simulated tasks")
    task_cls, expert_cls = record_cli.find_task_and_expert(request.task)
    binary = request.policy == "expert-binary"
    cfg = env_mod.EnvConfig(render_images=False, tactile_grid=False, scheme="binary" if binary else "dual")
    env = env_mod.TaskEnv(task_cls(), cfg)
    try:
        stop.on_emergency(lambda: env.gripper.set_torque(False))
        expert = expert_cls(binary=binary)
        seed = request.seed + index
        obs, info = env.reset(seed=seed)
        expert.reset(env, obs)
        trace = [float(obs["force_z_n"])]
        done = False
        limit_s = request.max_duration_s or float("inf")
        while not done and not stop.is_set() and float(info.get("time_s", 0.0)) < limit_s:
            obs, _r, terminated, truncated, info = env.step(expert.act(obs, info))
            trace.append(float(obs["force_z_n"]))
            done = bool(terminated or truncated)
        success = bool(info.get("success")) if done else False
        failure = None if success else (info.get("failure") if done else ("stopped" if stop.is_set() else "timeout"))
        return RolloutResult(
            index=index,
            seed=seed,
            success=success,
            failure=failure,
            peak_force_n=float(np.min(trace)) if trace else None,
            duration_s=float(info.get("time_s", 0.0)),
            force_trace_n=trace,
        )
    finally:
        env.close()


def _checkpoint_rollout(request: RolloutRequest, index: int, stop: StopSignal) -> RolloutResult:
    """One rollout of a checkpoint through ``farm eval``'s library path (policy, observation adapter and
    the variant's gripper scheme exactly as ``farm eval`` runs them); the stop signal ends the run after
    this rollout (the rollout runs in its own simulated world, faster than real time)."""
    cli = _import("app.cli.commands.eval", "the policy evaluation of `farm eval`")
    evaluate = getattr(cli, "evaluate_checkpoint", None)
    if evaluate is None:
        raise UnavailableError("app.cli.commands.eval has no evaluate_checkpoint to run a checkpoint")
    if request.checkpoint_path is None:
        raise UnavailableError("the run has no checkpoint")
    records: list[Any] = []
    seed = request.seed + index
    result = evaluate(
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
    """What :func:`default_rollout` needs, checked before a run starts: a simulated rig, and the run's
    checkpoint folder (policy ``checkpoint``) still on disk."""
    if not rig.is_sim:
        raise UnavailableError("rollouts on the real rig need the deployment runner (not wired in this build)")
    expert = request.policy in ("expert", "expert-binary")
    if not expert and (request.checkpoint_path is None or not Path(request.checkpoint_path).is_dir()):
        raise UnavailableError(
            f"the run's checkpoint folder {request.checkpoint_path} is not there (moved or deleted?): "
            "register it again and create a new run"
        )


def default_rollout(rig: Rig, request: RolloutRequest, index: int, stop: StopSignal) -> RolloutResult:
    """One rollout of the run's policy (simulation: in a fresh task world with automatic success)."""
    default_rollout_check(rig, request)
    try:
        if request.policy in ("expert", "expert-binary"):
            return _expert_rollout(request, index, stop)
        return _checkpoint_rollout(request, index, stop)
    except FarmError:
        raise


def repair_interrupted_episode(folder: Path) -> EpisodeFiles | None:
    """After a crash: mark the episode at ``folder`` incomplete on disk (statistics recomputed from the
    readable part of its MCAP file, which is never modified) and return what is there; None without files."""
    if not (folder / "episode.json").is_file():
        return None
    rec_mod = _import("farm_core.recording", "the episode recorder")
    for meta in rec_mod.scan_episodes(folder.parent, repair=True):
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


def preload_policy_stack() -> None:
    """Import torch and diffusers now, and build the shared FEATS estimator. Deployment runs load them in a
    worker thread; doing that for the first time while the simulated rig renders through Mesa's EGL
    crashes the process (triton's and Mesa's LLVM collide), so the server loads them before the rig
    starts. The estimator's backend takes seconds to build; built here, no episode start waits for it
    (a sensor with its own marker reference: :func:`preload_sensor_estimator` once the rig is up)."""
    for name in ("torch", "diffusers"):
        try:
            importlib.import_module(name)
        except ImportError as err:
            log.info("policy stack not preloaded (%s): %s", name, err)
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
