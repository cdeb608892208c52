"""One rollout of a policy on a hardware rig, through the same policy runner and controller as in simulation.

:func:`run_rig_rollout` runs :meth:`farm_core.control.runner.PolicyRunner.run_realtime` on the rig: the
arm streams the policy's poses (the policy frame mapped to the robot base by the hand-eye calibration,
clamped by the rig's ``[safety]`` limits) through its driver, the gripper runs the variant's scheme of the
dual-mode controller once per tactile frame on the FEATS force of that frame, and the wrist camera, the
tactile force and the gripper width feed the observation history exactly as the dataset builder made the
features (:class:`~farm_core.eval.observation.PolicyObservationAdapter`). The policy is a
:class:`~farm_core.control.actions.ChunkPolicy`; a deployment hands it a
:class:`~farm_core.control.inference_process.ProcessChunkPolicy`, so inference runs in its own process.

The rollout ends when the operator says so (``end``), the run stops (``stop``), the time limit passes, or
a safety check fails (:class:`~farm_core.control.rig_safety.RolloutGuard`, the runner's wrench and arm
error checks, a driver fault in the gripper loop); :func:`failure_code` names why. Every target and each
clamp go to ``on_target``, for the episode.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from farm_core.control.actions import ActionLayout, ChunkPolicy
from farm_core.control.deployment_settings import DeploymentSettings, SafetySettings
from farm_core.control.observation import ForceEstimate, RigSnapshot
from farm_core.control.rig_safety import ClampFn, LoggedSafetyLimits, RolloutGuard, SqueezeCappedController
from farm_core.control.rotation import pose9_from_matrix
from farm_core.control.runner import PolicyRunner
from farm_core.control.runner_config import RunnerConfig, RunResult
from farm_core.devices.samples import TactileFrame
from farm_core.errors import DataError
from farm_core.eval.observation import PolicyObservationAdapter
from farm_core.rig.rig import Rig

#: how long the arm may take to reach the start pose (s)
START_MOVE_TIMEOUT_S = 60.0


@dataclass(frozen=True)
class RigRolloutPlan:
    """How a checkpoint rolls out on a rig: its ``variant``, horizons, the dataset step ``dt_s`` (s), the
    observation adapter, the rig's safety and deployment settings, and the time limit (s)."""

    variant: str
    n_obs_steps: int
    n_action_steps: int
    dt_s: float
    adapter: PolicyObservationAdapter
    safety: SafetySettings
    deployment: DeploymentSettings
    max_duration_s: float

    def runner_config(self) -> RunnerConfig:
        """The runner's timing and frames (hand-eye: policy frame -> base, body -> end effector)."""
        T_base_policy, T_body_ee = self.deployment.frames()
        return RunnerConfig(
            policy_rate_hz=1.0 / self.dt_s,
            action_dt_s=self.dt_s,
            n_action_steps=self.n_action_steps,
            n_obs_steps=self.n_obs_steps,
            max_duration_s=self.max_duration_s,
            prefetch_margin_steps=2,
            # the guard ends a rollout on a stale tactile frame long before the gripper loop gives up on it
            tactile_timeout_s=max(1.0, 4 * self.safety.max_sensor_age_s),
            T_base_policy=tuple(tuple(float(x) for x in row) for row in T_base_policy),
            T_body_ee=tuple(tuple(float(x) for x in row) for row in T_body_ee),
        )


ForceFn = Callable[[TactileFrame], ForceEstimate]


class SnapshotObservation:
    """The runner's observation builder on a hardware rig: a snapshot -> the policy's features."""

    def __init__(self, adapter: PolicyObservationAdapter) -> None:
        self.adapter = adapter

    def __call__(self, snapshot: RigSnapshot) -> dict[str, np.ndarray]:
        """The features of ``snapshot`` (wrist frame, FEATS grid of the newest tactile frame, motor width, pose
        of the gripper body in the policy frame); :class:`DataError` without a wrist frame."""
        snap = snapshot
        if snap.camera is None:
            raise DataError("no wrist camera frame to observe: the camera is not streaming")
        grid = snap.force.grid_n if snap.force is not None and snap.force.grid_n is not None else None
        obs: dict[str, Any] = {
            "image": snap.camera.image,
            "pose": pose9_from_matrix(snap.T_policy_body),
            "width_m": snap.gripper.width_m if snap.gripper is not None else 0.0,
            "tactile_grid": grid if grid is not None else np.zeros((3, 24, 32)),
            "tactile_image": snap.tactile.image if snap.tactile is not None else None,
            "t_ns": snap.t_ns,
        }
        return self.adapter(obs)


def move_to_start(
    rig: Rig,
    T_start: np.ndarray,
    max_speed_m_s: float,
    max_angular_speed_rad_s: float,
    timeout_s: float = START_MOVE_TIMEOUT_S,
    tolerance_m: float = 0.005,
) -> None:
    """Move the arm to ``T_start`` (4x4, robot base): targets streamed to its impedance tracker along the
    straight line (position) and the shortest rotation, at most ``max_speed_m_s`` and
    ``max_angular_speed_rad_s``, then wait until it is within ``tolerance_m``. Streaming keeps the motion
    the rollout's own (franky cannot switch a running torque motion to a trajectory)."""
    from scipy.spatial.transform import Rotation, Slerp

    arm = rig.arm
    if arm is None:
        raise DataError(f"rig '{rig.name}' has no arm to move to the start pose")
    T0 = arm.current_pose()
    dist = float(np.linalg.norm(T_start[:3, 3] - T0[:3, 3]))
    rots = Rotation.from_matrix(np.stack([T0[:3, :3], T_start[:3, :3]]))
    angle = float((rots[1] * rots[0].inv()).magnitude())
    period_s = 0.05
    steps = max(1, int(np.ceil(max(dist / max_speed_m_s, angle / max_angular_speed_rad_s) / period_s)))
    slerp = Slerp([0.0, 1.0], rots)
    for k in range(1, steps + 1):
        a = k / steps
        T = np.eye(4)
        T[:3, :3] = slerp([a]).as_matrix()[0]
        T[:3, 3] = (1 - a) * T0[:3, 3] + a * T_start[:3, 3]
        arm.send_target(T)
        time.sleep(period_s)
    deadline = time.monotonic() + timeout_s
    while float(np.linalg.norm(arm.current_pose()[:3, 3] - T_start[:3, 3])) > tolerance_m:
        if time.monotonic() > deadline:
            raise DataError(f"the arm did not reach the start pose within {timeout_s:.0f} s")
        time.sleep(period_s)


@dataclass
class RigRolloutOutcome:
    """What one rollout did: the runner's result, who or what ended it (``failure`` code, ``reason``
    message) and the filtered normal force per gripper step (N, FEATS sign)."""

    result: RunResult
    failure: str | None
    reason: str
    force_trace_n: list[float]
    squeeze_capped: int


def failure_code(result: RunResult, guard: RolloutGuard) -> tuple[str | None, str]:
    """``(code, message)`` of how a rollout ended: None for the operator's end (the operator labels it),
    ``stopped``, ``timeout``, a guard's code (``stale_tactile``, ``gripper_fault``, ...), ``arm_error``,
    ``safety_stop`` (wrench limit) or ``error``."""
    if guard.fault is not None:
        return guard.fault
    if result.reason == "done":
        return (None, "ended by the operator") if guard.ended_by == "operator" else ("stopped", "the run stopped")
    if result.reason == "stopped":
        return "stopped", "the run stopped"
    if result.reason == "duration":
        return "timeout", "the run's time limit passed"
    message = result.error or result.reason
    if "arm" in message and ("reported" in message or "reflex" in message or "reaction" in message):
        return "arm_error", message
    if result.reason == "safety":
        return "safety_stop", message
    for kind, code in (("gripper", "gripper_fault"), ("tactile", "tactile_fault"), ("camera", "camera_fault")):
        if kind in message:
            return code, message
    return "error", message


def run_rig_rollout(
    rig: Rig,
    plan: RigRolloutPlan,
    policy: ChunkPolicy,
    force: ForceFn,
    end: threading.Event,
    stop: threading.Event,
    on_target: ClampFn | None = None,
) -> RigRolloutOutcome:
    """One rollout of ``policy`` on ``rig`` from where the arm is now (see the module docstring)."""
    layout = ActionLayout.for_variant(plan.variant)
    assert rig.gripper is not None
    controller = SqueezeCappedController(rig.gripper, scheme=layout.gripper_scheme)
    controller.max_squeeze_n = plan.safety.max_squeeze_n
    guard = RolloutGuard(rig, plan.safety.max_sensor_age_s, end, stop)
    guard.check_devices()  # a sensor already stale or a device in fault: no rollout starts
    plan.adapter.reset()
    runner = PolicyRunner(
        rig,
        policy,
        layout,
        SnapshotObservation(plan.adapter),
        force_estimator=force,
        controller=controller,
        config=plan.runner_config(),
        safety=LoggedSafetyLimits(plan.safety.limits(), on_target=on_target),
        done=guard,
    )
    result = runner.run_realtime()
    code, reason = failure_code(result, guard)
    trace = [float(f) for _, f in result.force_trace]
    return RigRolloutOutcome(result, code, reason, trace, controller.capped)


def load_checkpoint_policy(path: str, device: str = "cpu") -> Any:
    """The policy of checkpoint folder ``path`` on ``device``, built where it runs (the inference process:
    a module-level factory for :class:`~farm_core.control.inference_process.ProcessChunkPolicy`)."""
    from farm_core.policy.checkpoint import load_policy

    return load_policy(path, device=device)


def feats_force_fn(pipeline: Any) -> ForceFn:
    """The runner's force estimator from a :class:`farm_core.force.pipeline.TactileForcePipeline`: the FEATS
    grid (3x24x32, N per cell) and total normal force (N, FEATS sign) of each tactile frame."""

    def estimate(frame: TactileFrame) -> ForceEstimate:
        if frame.image is None:
            return ForceEstimate(frame.t_ns, 0.0, np.zeros((3, 24, 32)))
        tf = pipeline(frame)
        grid = np.asarray(tf.estimate.grid_n, dtype=np.float64)
        return ForceEstimate(frame.t_ns, float(tf.normal_force_n), grid)

    return estimate
