"""Rollouts through :class:`farm_core.control.runner.PolicyRunner` in stepped mode (``farm eval --mode runner``).

The simulated arm (``sim.devices.SimArm``), the task's gripper and a GelSight twin form the rig; the
runner ticks once per dataset step (``1 / dt_s``), runs the variant's gripper scheme on every tactile
frame (dual-mode, width-only or binary), limits the arm with :class:`~farm_core.control.safety.SafetyLimits`,
and releases each chunk ``latency_s`` of simulation time after its observation (actions already due are
dropped). Observations come from the adapter on the wrist frame rendered at each tick and the newest
tactile frame; the task's automatic success detection ends a rollout, as does the flange torque limit
(``safety_stop``) or the time limit (``timeout``). The runner is the deployment's own control loop, so
these rollouts run on it rather than on :mod:`farm_core.eval.episode`'s loop of environment steps.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from farm_core.control.actions import ActionLayout
from farm_core.control.observation import ForceEstimate, RigSnapshot, ground_truth_force
from farm_core.control.rotation import pose9_from_matrix
from farm_core.control.runner import PolicyRunner
from farm_core.control.runner_config import RunnerConfig, RunResult
from farm_core.devices.samples import TactileFrame
from farm_core.eval.checkpoints import CheckpointInfo
from farm_core.eval.observation import MemoGrid, PolicyObservationAdapter
from farm_core.eval.records import RolloutRecord, peak_force
from farm_core.rig.rig import Rig
from sim.contact import TactileRenderer
from sim.devices import SimArm, SimTactile
from sim.rig import default_tactile_renderer
from sim.tasks.base import TaskOutcome
from sim.tasks.env import EnvConfig, TaskEnv
from sim.tasks.registry import task_entry


@dataclass(frozen=True)
class RunnerRollouts:
    """How the runner rolls a checkpoint out: ``task``, the checkpoint's horizons (``info``), the policy's
    observation ``adapter``, the dataset step ``dt_s``, a time cap ``max_duration_s`` (besides the task's),
    the simulated inference latency and the FEATS grid (None: the rollouts' force is the pad's)."""

    task: str
    info: CheckpointInfo
    adapter: PolicyObservationAdapter
    dt_s: float
    max_duration_s: float | None
    latency_s: float = 0.0
    feats: MemoGrid | None = None


class _Rollout:
    """One rollout's callbacks for the runner (observation, force estimate, done) and its force trace."""

    def __init__(self, plan: RunnerRollouts, env: TaskEnv, renderer: TactileRenderer | None) -> None:
        self.plan = plan
        self.env = env
        self.world = env.world
        self.renderer = renderer
        self.t_s: list[float] = []
        self.f_n: list[float] = []
        self.decided: list[TaskOutcome] = []

    def estimate(self, frame: TactileFrame) -> ForceEstimate:
        feats = self.plan.feats
        if feats is None or frame.image is None:
            return ground_truth_force(frame)
        grid = np.asarray(feats(frame.image), dtype=np.float64)
        return ForceEstimate(frame.t_ns, float(grid[2].sum()), grid)

    def observe(self, snapshot: RigSnapshot) -> dict[str, np.ndarray]:
        world = self.world
        w, h = self.plan.adapter.config.camera_size
        frame = snapshot.tactile
        grid = frame.grid_gt_n if frame is not None and frame.grid_gt_n is not None else None
        obs: dict[str, Any] = {
            "image": world.render_wrist(w, h),
            "pose": pose9_from_matrix(snapshot.T_policy_body),
            "width_m": world.finger_gap_m(),
            "tactile_grid": grid if grid is not None else world.gel_contact().grid_n,
            "tactile_image": frame.image if frame is not None else None,
            "t_ns": snapshot.t_ns,
        }
        if obs["tactile_image"] is None and self.renderer is not None:
            obs["tactile_image"] = self.renderer(world.gel_contact())
        return self.plan.adapter(obs)

    def done(self, snap: RigSnapshot) -> bool:
        world, env = self.world, self.env
        force = snap.force.normal_n if snap.force is not None else float(world.pad_force_n()[2])
        self.t_s.append(world.time_s)
        self.f_n.append(force)
        limit = env.task.config.ee_torque_limit_nm
        if limit > 0 and env.flange_torque_nm() > limit:
            self.decided.append(TaskOutcome(False, "safety_stop", "end-effector torque limit"))
            return True
        outcome = env.task.check(world.model, world.data)
        if outcome is not None:
            self.decided.append(outcome)
            return True
        return False

    def outcome(self, result: RunResult) -> tuple[bool, str | None]:
        """(success, failure) of the finished rollout."""
        world, task = self.world, self.env.task
        if self.decided:
            return self.decided[-1].success, self.decided[-1].failure
        if result.reason in ("safety", "error"):
            return False, f"safety: {result.error}"
        if world.time_s >= task.config.max_duration_s - 1e-9:
            to = task.timeout_outcome(world.model, world.data)
            return to.success, to.failure
        return False, "timeout"


def _runner_config(plan: RunnerRollouts, limit_s: float) -> RunnerConfig:
    return RunnerConfig(
        policy_rate_hz=1.0 / plan.dt_s,
        action_dt_s=plan.dt_s,
        n_action_steps=plan.info.n_action_steps,
        n_obs_steps=plan.info.n_obs_steps,
        simulated_inference_latency_s=plan.latency_s,
        max_duration_s=limit_s,
    )


def runner_stats(result: RunResult) -> dict[str, Any]:
    """The runner's statistics of one rollout (ticks, chunks, actions executed and dropped, clamps)."""
    return {
        "reason": result.reason,
        "policy_ticks": result.policy_ticks,
        "chunks": result.chunks,
        "actions_executed": result.actions_executed,
        "actions_dropped": result.actions_dropped,
        "control_steps": result.control_steps,
        "safety_clamps": result.safety_clamps,
    }


def _run_one(
    plan: RunnerRollouts, env: TaskEnv, policy: Any, renderer: TactileRenderer | None, index: int, seed: int
) -> tuple[RolloutRecord, RunResult]:
    """One rollout from ``seed`` on a fresh simulated arm and GelSight twin in ``env``'s world."""
    wall0 = time.perf_counter()
    world = env.world
    env.reset(seed=seed)
    policy.reset()
    plan.adapter.reset()
    tactile = SimTactile(f"{plan.task}.eval.tactile", world, renderer=renderer)
    arm = SimArm(f"{plan.task}.eval.arm", world)
    rig = Rig(name="sim-eval", clock=world, tactile=tactile, gripper=env.gripper, arm=arm, is_sim=True)
    rig.connect()
    limit_s = float(env.task.config.max_duration_s)
    if plan.max_duration_s is not None:
        limit_s = min(limit_s, plan.max_duration_s)
    rollout = _Rollout(plan, env, renderer)
    runner = PolicyRunner(
        rig,
        policy,
        ActionLayout.for_variant(plan.info.variant),
        rollout.observe,
        force_estimator=rollout.estimate,
        config=_runner_config(plan, limit_s),
        done=rollout.done,
    )
    try:
        result = runner.run_stepped(world.step_for)
    finally:
        tactile.disconnect()
        arm.disconnect()
    success, failure = rollout.outcome(result)
    rec = RolloutRecord(
        index=index,
        seed=seed,
        success=bool(success),
        failure=None if success else str(failure),
        steps=result.policy_ticks,
        duration_s=world.time_s,
        wall_s=time.perf_counter() - wall0,
        peak_force_n=peak_force(rollout.f_n),
        terminated=bool(rollout.decided),
        truncated=not rollout.decided,
        force_t_s=rollout.t_s,
        force_n=rollout.f_n,
    )
    return rec, result


def run_runner_rollouts(
    plan: RunnerRollouts,
    policy: Any,
    n: int,
    seed: int,
    on_rollout: Callable[[RolloutRecord], None] | None = None,
    stats: list[dict[str, Any]] | None = None,
) -> list[RolloutRecord]:
    """``n`` rollouts (seeds ``seed..seed+n-1``) through the policy runner in stepped mode (see the module
    docstring). ``stats`` receives the runner's statistics per rollout (:func:`runner_stats`)."""
    env = TaskEnv(
        task_entry(plan.task).make_task(),
        EnvConfig(render_images=False, tactile_grid=False, control_period_s=plan.dt_s),
    )
    obs_cfg = plan.adapter.config
    renderer = default_tactile_renderer() if (obs_cfg.needs_tactile_image or plan.feats is not None) else None
    records: list[RolloutRecord] = []
    try:
        for i in range(n):
            rec, result = _run_one(plan, env, policy, renderer, i, seed + i)
            records.append(rec)
            if stats is not None:
                stats.append(runner_stats(result))
            if on_rollout is not None:
                on_rollout(rec)
    finally:
        env.close()
    return records
