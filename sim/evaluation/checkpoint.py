"""``farm eval``'s library path: roll a policy checkpoint out on a simulated task, success rate and W1.

:func:`evaluate_checkpoint` loads the checkpoint (a checkpoint folder or a ``farm train`` output folder),
runs N rollouts (seeds S..S+N-1) on the MuJoCo task faster than real time and summarises them (95 % Wilson
interval, equal-mass W1 between the demonstrations' and the rollouts' normal forces). The demonstrations
are the dataset the checkpoint was trained on (named in its config) or ``demos``.

Two ways to step: ``mode="env"`` executes one action per ``TaskEnv.step`` (the environment's gripper
controller in the variant's scheme; inference pauses the simulation, through
:func:`farm_core.eval.evaluation.evaluate_policy`); ``mode="runner"`` runs
:class:`farm_core.control.runner.PolicyRunner` in stepped mode (:mod:`sim.evaluation.runner`).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from farm_core.errors import ConfigurationError
from farm_core.eval.checkpoints import CheckpointInfo, checkpoint_info
from farm_core.eval.demos import DemoContext, demo_context
from farm_core.eval.evaluation import (
    EvaluationResult,
    evaluate_policy,
    evaluation_result,
    rollout_config_for,
    write_json,
)
from farm_core.eval.feats import feats_grid_fn, rollout_force_estimator
from farm_core.eval.observation import MemoGrid, ObservationConfig, PolicyObservationAdapter
from farm_core.eval.records import RolloutRecord
from farm_core.eval.rollouts import default_force
from farm_core.policy.preload import preload_policy_stack
from sim.evaluation.env import make_env_factory
from sim.evaluation.runner import RunnerRollouts, run_runner_rollouts
from sim.tasks.registry import TASK_NAMES

log = logging.getLogger(__name__)

#: the ways :func:`evaluate_checkpoint` steps the simulation
MODES = ("env", "runner")


@dataclass
class _Setup:
    """What a checkpoint's rollouts need: the checkpoint, its demonstrations, the policy, the observation."""

    info: CheckpointInfo
    ctx: DemoContext
    obs_cfg: ObservationConfig
    device: str
    policy: Any
    feats: MemoGrid | None


def _check(task: str, rollouts: int, mode: str) -> None:
    if task not in TASK_NAMES:
        raise ConfigurationError(f"unknown task '{task}' (expected one of {', '.join(TASK_NAMES)})")
    if rollouts < 1:
        raise ConfigurationError("--rollouts must be >= 1")
    if mode not in MODES:
        raise ConfigurationError(f"unknown evaluation mode '{mode}' (expected 'env' or 'runner')")


def _setup(
    checkpoint: str | Path,
    task: str,
    demos: str | Path | None,
    device: str | None,
    force_source: str | None,
    width_source: str | None,
) -> _Setup:
    import torch

    from farm_core.policy.checkpoint import load_policy

    info = checkpoint_info(checkpoint)
    # a shipped checkpoint's dataset is not on this machine: the facts it recorded at ship time stand in
    ctx = demo_context(Path(demos)) if demos is not None else demo_context(info.dataset, info.demonstrations)
    if ctx.task is not None and ctx.task != task:
        log.warning("the demonstrations are of task '%s', evaluating on '%s'", ctx.task, task)
    obs_cfg = ObservationConfig(
        variant=info.variant,
        image_size=info.image_size,
        force_source=force_source or ctx.force_source,  # type: ignore[arg-type]
        width_source=width_source or ctx.width_source,  # type: ignore[arg-type]
        gripper_closed_below_m=ctx.gripper_closed_below_m,
        camera_size=ctx.camera_size,
        camera_zoom=ctx.camera_zoom,
    )
    dev = device or ("cuda" if torch.cuda.is_available() else "cpu")
    policy = load_policy(info.path, device=dev)
    # demonstrations measured with FEATS: the rollouts' forces are FEATS estimates too (one pass per frame)
    feats = MemoGrid(feats_grid_fn(ctx.force_estimator)) if obs_cfg.force_source == "feats" else None
    return _Setup(info, ctx, obs_cfg, dev, policy, feats)


def _extra(
    s: _Setup, adapter: PolicyObservationAdapter, mode: str, runner_stats: list[dict[str, Any]]
) -> dict[str, Any]:
    """What ``evaluation.json`` says beyond the summary: the checkpoint, the demonstrations, how it ran."""
    return {
        "checkpoint": str(s.info.path),
        "checkpoint_step": s.info.step,
        "demos": str(s.ctx.source) if s.ctx.source is not None else None,
        "n_demos": len(s.ctx.forces),
        "device": s.device,
        "dt_s": s.ctx.dt_s,
        "observation": s.obs_cfg.to_dict(),
        "mode": mode,
        **({"runner": runner_stats} if mode == "runner" else {}),
        "rollout_force": "feats" if s.feats is not None else "pad (ground truth)",
        # which estimator made the demonstrations' force, and which the rollouts' (when FEATS)
        "demos_force_estimator": s.ctx.force_estimator,
        "rollout_force_estimator": rollout_force_estimator() if s.feats is not None else None,
        "aruco_misses": adapter.aruco_misses,
    }


def evaluate_checkpoint(
    checkpoint: str | Path,
    task: str,
    rollouts: int,
    seed: int,
    out: str | Path | None = None,
    demos: str | Path | None = None,
    max_duration_s: float | None = None,
    device: str | None = None,
    force_source: str | None = None,
    width_source: str | None = None,
    plots: bool = True,
    on_rollout: Callable[[RolloutRecord], None] | None = None,
    mode: str = "env",
    latency_s: float | None = 0.0,
) -> EvaluationResult:
    """``rollouts`` rollouts of ``checkpoint`` on ``task`` from ``seed`` (see the module docstring); with
    ``out`` the evaluation folder (traces, plots, ``summary.json``, ``evaluation.json``).

    ``mode``: ``"env"`` steps the task environment one action per dataset step (its own gripper
    controller in the variant's scheme); ``"runner"`` runs the policy runner in stepped mode
    (:func:`~sim.evaluation.runner.run_runner_rollouts`, chunks released ``latency_s`` after their
    observation; None: after the chunk time this policy measures on this machine, as a deployment sees)."""
    preload_policy_stack()  # before the simulator renders (see its docstring)
    _check(task, rollouts, mode)
    s = _setup(checkpoint, task, demos, device, force_source, width_source)
    factory, facts = make_env_factory(
        task, s.info.variant, s.obs_cfg, s.ctx.dt_s, tactile_image=s.obs_cfg.needs_tactile_image or s.feats is not None
    )
    adapter = PolicyObservationAdapter(
        s.obs_cfg, aruco=facts["aruco"] if s.obs_cfg.width_source == "aruco" else None, feats_grid=s.feats
    )
    cfg = rollout_config_for(s.info, s.ctx.dt_s, max_duration_s)
    t0 = time.perf_counter()
    runner_stats: list[dict[str, Any]] = []
    latency_info: dict[str, Any] = {}
    if mode == "runner":
        from farm_core.policy.timing import chunk_latency_s

        latency_info["latency"] = "measured" if latency_s is None else "given"
        latency_s = chunk_latency_s(s.policy) if latency_s is None else latency_s
        latency_info["latency_s"] = round(latency_s, 4)
        horizon_s = s.info.n_action_steps * s.ctx.dt_s
        if latency_s >= horizon_s:
            log.warning(
                "inference latency %.2f s is at least the execution horizon %.2f s: every chunk's actions are due "
                "before it arrives and the arm never moves (is another job using the cores?)",
                latency_s,
                horizon_s,
            )
        plan = RunnerRollouts(task, s.info, adapter, s.ctx.dt_s, max_duration_s, latency_s, s.feats)
        records = run_runner_rollouts(plan, s.policy, rollouts, seed, on_rollout, runner_stats)
        result = evaluation_result(
            records, task=task, variant=s.info.variant, seed=seed, demos=s.ctx, out_dir=out, plots=plots
        )
    else:
        result = evaluate_policy(
            factory,
            s.policy,
            task=task,
            variant=s.info.variant,
            n=rollouts,
            seed=seed,
            obs_fn=adapter,
            rollout_config=cfg,
            demos=s.ctx,
            force_fn=s.feats.force_fn if s.feats is not None else default_force,
            out_dir=out,
            plots=plots,
            progress=on_rollout,
        )
    result.extra.update(_extra(s, adapter, mode, runner_stats))
    result.extra.update(latency_info)
    result.extra["wall_s"] = round(time.perf_counter() - t0, 3)
    if out is not None:
        write_json(Path(out) / "evaluation.json", result.to_dict())
    return result
