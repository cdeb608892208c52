"""Deployment runs on a hardware rig, as a lab runs them: the rollout adapter of the lab runtime for a rig
that is not simulated, and the operator's desk that paces it.

For every rollout of a run (:func:`hardware_rollout`, called by the runtime's rollout thread):

1. the arm moves to the run's start pose (the rig file's ``[deployment]`` start pose, else where the arm
   was when the run started), with the gripper opened;
2. the run waits until the operator says the scene is reset (:meth:`OperatorDesk.scene_ready`, the API's
   ``POST /deployment-runs/{id}/scene-ready``);
3. the policy runs through :func:`farm_core.control.rig_rollout.run_rig_rollout` (the simulation's
   runner and dual-mode controller, inference in a child process) while the recorder writes the episode
   (every device stream at its native rate, the FEATS force, the policy's targets and each safety clamp
   on ``/targets/policy``), until the operator ends it (``POST .../end-rollout``), the run stops, the time
   limit passes or a safety check stops it;
4. the episode is saved under ``runs/<R>/episodes/rollout-NNN`` with how it ended in its notes, and the
   rollout is reported without an automatic outcome: the operator labels it (``PUT /rollouts/{id}/label``).

The policy's inference process and the FEATS pipeline are built once per run (:class:`_RunContext`) and
closed after its last rollout, when it stops, or when it fails.
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from app.services.activities import RolloutNotStartedError, RolloutRequest, RolloutResult, StopSignal
from app.services.errors import ConflictError, UnavailableError
from farm_core.control.deployment_settings import DeploymentSettings, parse_deployment, parse_safety
from farm_core.control.inference_process import ProcessChunkPolicy
from farm_core.control.rig_rollout import (
    RigRolloutOutcome,
    RigRolloutPlan,
    feats_force_fn,
    load_checkpoint_policy,
    move_to_start,
    run_rig_rollout,
)
from farm_core.control.safety import ClampReport
from farm_core.errors import FarmError, SafetyError
from farm_core.recording import Recorder, RecorderConfig
from farm_core.recording.derived import feats_force_stream
from farm_core.rig import Rig

log = logging.getLogger(__name__)

#: a rollout's time limit when the run sets none (s)
DEFAULT_MAX_DURATION_S = 60.0
#: how long the episode goes on recording after the rollout ended, so it shows the rig coming to rest (s)
SETTLE_S = 0.3
PHASES = ("idle", "moving_to_start", "waiting_for_scene", "rolling_out", "saving")


class OperatorDesk:
    """What the operator sees of, and says to, the hardware run in progress (one per server process)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.run_id: int | None = None
        self.index: int | None = None
        self.phase = "idle"
        self.message: str | None = None
        self.last: dict[str, Any] | None = None
        self._ready = threading.Event()
        self._end = threading.Event()

    def status(self, run_id: int) -> dict[str, Any]:
        """The run's phase, rollout index and message, and the last rollout's end (idle for other runs)."""
        with self._lock:
            current = self.run_id == run_id
            return {
                "run_id": run_id,
                "phase": self.phase if current else "idle",
                "index": self.index if current else None,
                "message": self.message if current else None,
                "last_rollout": self.last if current else None,
            }

    def set_phase(self, run_id: int, index: int | None, phase: str, message: str | None = None) -> None:
        """Say what the run is doing now (one of :data:`PHASES`)."""
        with self._lock:
            self.run_id, self.index, self.phase, self.message = run_id, index, phase, message

    def scene_ready(self, run_id: int) -> None:
        """The operator reset the scene: the waiting rollout of ``run_id`` starts (409 when none waits)."""
        with self._lock:
            if self.run_id != run_id or self.phase not in ("moving_to_start", "waiting_for_scene"):
                raise ConflictError(f"deployment run {run_id} is not waiting for the scene to be reset")
            self._ready.set()

    def end_rollout(self, run_id: int) -> None:
        """The operator ends the running rollout of ``run_id`` (409 when none runs); the run goes on."""
        with self._lock:
            if self.run_id != run_id or self.phase != "rolling_out":
                raise ConflictError(f"deployment run {run_id} has no rollout running")
            self._end.set()

    def wait_for_scene(self, run_id: int, index: int, stop: StopSignal) -> bool:
        """Wait until the operator says the scene is reset (True) or the run stops (False)."""
        self.set_phase(run_id, index, "waiting_for_scene", "reset the scene, then press 'scene ready'")
        while not stop.is_set():
            if self._ready.wait(0.05):
                return True
        return False

    def begin(self, run_id: int, index: int) -> threading.Event:
        """A new rollout: clears the operator's signals; returns the event that ends it."""
        self._ready.clear()
        self._end.clear()
        self.set_phase(run_id, index, "moving_to_start", "the arm moves to the start pose")
        return self._end

    def finish(self, run_id: int, last: dict[str, Any] | None, idle: bool) -> None:
        with self._lock:
            if self.run_id == run_id:
                self.last = last
                if idle:
                    self.phase, self.message = "idle", None


DESK = OperatorDesk()


@dataclass
class _RunContext:
    """What the rollouts of one run share: the plan, the policy's process, the FEATS pipeline, start pose."""

    run_id: int
    plan: RigRolloutPlan
    policy: ProcessChunkPolicy
    pipeline: Any
    T_start: np.ndarray
    checkpoint: str

    def close(self) -> None:
        self.policy.close()


_contexts: dict[int, _RunContext] = {}


def _settings(rig: Rig) -> tuple[Any, DeploymentSettings]:
    cfg = rig.config
    where = f"rig '{rig.name}'"
    return parse_safety(cfg.safety if cfg else None, where), parse_deployment(cfg.deployment if cfg else None, where)


def check_hardware_rollout(rig: Rig, request: RolloutRequest) -> None:
    """What a hardware run needs, checked before it starts (UnavailableError, ConfigurationError): a
    checkpoint policy on disk, an arm, a gripper, a tactile sensor and a camera, valid ``[safety]`` and
    ``[deployment]`` tables and a readable hand-eye calibration when one is named."""
    if request.policy != "checkpoint":
        raise UnavailableError(f"policy '{request.policy}' is a scripted expert: it runs only in simulation")
    if request.checkpoint_path is None or not Path(request.checkpoint_path).is_dir():
        raise UnavailableError(f"the run's checkpoint folder {request.checkpoint_path} is not there")
    missing = [k for k in ("arm", "gripper", "tactile", "camera") if getattr(rig, k) is None]
    if missing:
        raise UnavailableError(f"rig '{rig.name}' lacks {', '.join(missing)}: a rollout needs all four")
    _, deployment = _settings(rig)
    deployment.frames()


def _build_context(rig: Rig, request: RolloutRequest) -> _RunContext:
    from farm_core.eval.checkpoints import checkpoint_info
    from farm_core.eval.demos import demo_context
    from farm_core.eval.observation import ObservationConfig, PolicyObservationAdapter
    from farm_core.force.pipeline import TactileForcePipeline

    assert request.checkpoint_path is not None and rig.arm is not None and rig.camera is not None
    safety, deployment = _settings(rig)
    info = checkpoint_info(request.checkpoint_path)
    ctx = demo_context(info.dataset, info.demonstrations)
    obs_cfg = ObservationConfig(
        variant=info.variant,
        image_size=info.image_size,
        force_source="gt",  # the grid the adapter reads is the FEATS estimate of the newest tactile frame
        width_source="gripper",
        gripper_closed_below_m=ctx.gripper_closed_below_m,
        camera_size=rig.camera.resolution,
        camera_zoom=ctx.camera_zoom,
    )
    plan = RigRolloutPlan(
        variant=info.variant,
        n_obs_steps=info.n_obs_steps,
        n_action_steps=info.n_action_steps,
        dt_s=ctx.dt_s,
        adapter=PolicyObservationAdapter(obs_cfg),
        safety=safety,
        deployment=deployment,
        max_duration_s=request.max_duration_s or DEFAULT_MAX_DURATION_S,
    )
    pipeline = TactileForcePipeline.for_sensor(rig.tactile)
    T_start = deployment.start_pose(rig.arm.current_pose())
    policy = ProcessChunkPolicy(
        load_checkpoint_policy,
        str(info.path),
        deployment.inference_device,
        threads=deployment.inference_threads,
    )
    return _RunContext(request.run_id, plan, policy, pipeline, T_start, str(info.path))


def _context(rig: Rig, request: RolloutRequest) -> _RunContext:
    ctx = _contexts.get(request.run_id)
    if ctx is None:
        for other in list(_contexts):  # a run that ended without closing its process
            _contexts.pop(other).close()
        ctx = _contexts[request.run_id] = _build_context(rig, request)
    return ctx


def _close_context(run_id: int) -> None:
    ctx = _contexts.pop(run_id, None)
    if ctx is not None:
        ctx.close()


def _prepare(rig: Rig, ctx: _RunContext) -> None:
    """Open the gripper (torque on) and move the arm to the start pose, recovering a stopped arm first."""
    assert rig.arm is not None and rig.gripper is not None
    try:
        rig.gripper.set_torque(True)
        rig.gripper.set_width(rig.gripper.width_map.max_width_m)
    except FarmError as err:
        log.warning("run %d: could not open the gripper before the rollout: %s", ctx.run_id, err)
    if rig.arm.error is not None:
        rig.arm.recover()
    limits = ctx.plan.safety
    move_to_start(rig, ctx.T_start, limits.max_linear_speed_m_s, limits.max_angular_speed_rad_s)


def _target_logger(recorder: Recorder, stop: StopSignal, rig: Rig) -> Any:
    """``on_target`` for the runner: every target on ``/targets/policy`` (requested and sent position in m,
    clamp flags); no target once the run stops (the e-stop must not be undone by a tick in flight)."""

    def on_target(requested: np.ndarray, sent: np.ndarray, report: ClampReport) -> None:
        if stop.is_set():
            raise SafetyError("the run stopped: no more targets")
        values: dict[str, float | np.ndarray] = {
            "requested_position_m": requested[:3, 3],
            "sent_position_m": sent[:3, 3],
            "clamped": float(report.workspace_clamped or report.linear_speed_clamped or report.angular_speed_clamped),
            "workspace_clamped": float(report.workspace_clamped),
            "speed_clamped": float(report.linear_speed_clamped or report.angular_speed_clamped),
        }
        recorder.log_values("policy", rig.clock.now_ns(), values)

    return on_target


def _start_recorder(rig: Rig, request: RolloutRequest, index: int, ctx: _RunContext) -> Recorder:
    recorder = Recorder(rig, request.out_dir / "episodes", RecorderConfig(), derived=[feats_force_stream(ctx.pipeline)])
    notes = {
        "run_id": request.run_id,
        "rollout_index": index,
        "checkpoint": ctx.checkpoint,
        "start_pose_base": ctx.T_start.tolist(),
        "hand_eye": ctx.plan.deployment.hand_eye,
        "safety": ctx.plan.safety.model_dump(mode="json"),
    }
    try:
        recorder.start(task=request.task, operator="policy", notes=notes, episode_id=f"rollout-{index:03d}")
    except BaseException:
        recorder.stop()
        raise
    return recorder


def _save_episode(recorder: Recorder, outcome: RigRolloutOutcome | None, error: str | None) -> None:
    r = outcome.result if outcome is not None else None
    notes: dict[str, Any] = {
        "ended": outcome.reason if outcome is not None else error,
        "failure": outcome.failure if outcome is not None else "error",
    }
    if r is not None:
        notes["runner"] = {
            "reason": r.reason,
            "error": r.error,
            "policy_ticks": r.policy_ticks,
            "chunks": r.chunks,
            "actions_executed": r.actions_executed,
            "control_steps": r.control_steps,
            "safety_clamps": r.safety_clamps,
            "squeeze_capped": outcome.squeeze_capped if outcome is not None else 0,
        }
    try:
        recorder.save(notes=notes)
    except FarmError as err:  # kept as 'failed' on disk with what was recorded so far
        log.warning("rollout episode kept as failed: %s", err)
    finally:
        recorder.stop()


def _rollout(rig: Rig, request: RolloutRequest, index: int, stop: StopSignal, ctx: _RunContext) -> RolloutResult:
    end = DESK.begin(request.run_id, index)
    _prepare(rig, ctx)
    if not DESK.wait_for_scene(request.run_id, index, stop):
        raise RolloutNotStartedError(f"run {request.run_id} stopped before rollout {index} began")
    DESK.set_phase(request.run_id, index, "rolling_out", "the policy runs: 'end rollout' stops it")
    recorder = _start_recorder(rig, request, index, ctx)
    outcome: RigRolloutOutcome | None = None
    try:
        force = feats_force_fn(ctx.pipeline)
        logger = _target_logger(recorder, stop, rig)
        outcome = run_rig_rollout(rig, ctx.plan, ctx.policy, force, end, stop, on_target=logger)
        if stop.emergency_at_ns is not None:
            outcome.failure, outcome.reason = "estop", "the emergency stop was pressed"
    finally:
        DESK.set_phase(request.run_id, index, "saving", "saving the rollout's episode")
        time.sleep(SETTLE_S)
        _save_episode(recorder, outcome, None if outcome else "the rollout failed")
    folder = request.out_dir / "episodes" / f"rollout-{index:03d}"
    trace = outcome.force_trace_n
    last = {"index": index, "failure": outcome.failure, "reason": outcome.reason, "path": str(folder)}
    DESK.finish(request.run_id, last, idle=False)
    log.info("run %d rollout %d ended: %s", request.run_id, index, outcome.reason)
    return RolloutResult(
        index=index,
        seed=request.seed + index,
        success=None,  # a real rig has no success detector: the operator labels the rollout
        failure=outcome.failure,
        peak_force_n=float(min(trace)) if trace else None,
        duration_s=float(outcome.result.duration_s),
        force_trace_n=trace,
        path=str(folder),
    )


def hardware_rollout(rig: Rig, request: RolloutRequest, index: int, stop: StopSignal) -> RolloutResult:
    """Rollout ``index`` of a hardware run (see the module docstring); the run's shared parts are built at
    its first rollout and closed after its last, when it stops or when a rollout fails."""
    done = False
    try:
        ctx = _context(rig, request)
        result = _rollout(rig, request, index, stop, ctx)
        done = stop.is_set() or index >= request.n_rollouts - 1
        return result
    except BaseException:
        done = True
        raise
    finally:
        if done:
            _close_context(request.run_id)
            DESK.finish(request.run_id, DESK.last, idle=True)
