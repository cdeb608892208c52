"""One rollout of a checkpoint on a given task environment (``farm sim run --policy CHECKPOINT``)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from farm_core.errors import ConfigurationError
from farm_core.eval.checkpoints import CheckpointInfo, checkpoint_info
from farm_core.eval.demos import DemoContext, demo_context
from farm_core.eval.evaluation import rollout_config_for
from farm_core.eval.feats import feats_grid_fn
from farm_core.eval.observation import ObservationConfig, PolicyObservationAdapter
from farm_core.eval.rollouts import run_rollout
from farm_core.policy.preload import preload_policy_stack
from sim.evaluation.env import ENV_SCHEME, SimEvalEnv, variant_env
from sim.tasks.env import TaskEnv

_POLICIES: dict[str, tuple[Any, CheckpointInfo, DemoContext]] = {}


def cached_policy(checkpoint: str | Path) -> tuple[Any, CheckpointInfo, DemoContext]:
    """(policy, checkpoint info, demo context) of a checkpoint, loaded once per process."""
    import torch

    from farm_core.policy.checkpoint import load_policy

    info = checkpoint_info(checkpoint)
    key = str(info.path.resolve())
    if key not in _POLICIES:
        preload_policy_stack()
        dev = "cuda" if torch.cuda.is_available() else "cpu"
        _POLICIES[key] = (load_policy(info.path, device=dev), info, demo_context(info.dataset, info.demonstrations))
    return _POLICIES[key]


def _observation(env: TaskEnv, info: CheckpointInfo, ctx: DemoContext) -> ObservationConfig:
    """The checkpoint's observation, checked against what ``env`` produces."""
    period = float(env.config.control_period_s)
    if abs(period - ctx.dt_s) > 1e-9:
        raise ConfigurationError(
            f"the environment steps {period} s but the policy was trained on {ctx.dt_s} s steps: create the "
            f"TaskEnv with EnvConfig(control_period_s={ctx.dt_s})"
        )
    obs_cfg = ObservationConfig(
        variant=info.variant,
        image_size=info.image_size,
        force_source=ctx.force_source,
        width_source=ctx.width_source,
        gripper_closed_below_m=ctx.gripper_closed_below_m,
        camera_size=ctx.camera_size,
        camera_zoom=ctx.camera_zoom,
    )
    if obs_cfg.needs_grid and obs_cfg.force_source == "gt" and not env.config.tactile_grid:
        raise ConfigurationError(
            "this policy needs the force grid: create the TaskEnv with EnvConfig(tactile_grid=True)"
        )
    return obs_cfg


def run_checkpoint_episode(env: TaskEnv, checkpoint: str | Path, seed: int) -> dict[str, Any]:
    """One rollout of a checkpoint on a given ``TaskEnv`` (``farm sim run --policy CHECKPOINT``).

    The environment's wrist camera is re-rendered at the recording's size, the tactile image added when
    the variant needs it, and its gripper controller switched to the variant's scheme for the episode.
    Returns the final ``info`` with ``success``, ``failure``, ``duration_s``, ``steps`` and
    ``peak_force_n`` (the environment's, a magnitude).
    """
    policy, info, ctx = cached_policy(checkpoint)
    obs_cfg = _observation(env, info, ctx)
    w, h = obs_cfg.camera_size
    adapter = PolicyObservationAdapter(
        obs_cfg,
        aruco=env.world.aruco_width_config(w, h) if obs_cfg.width_source == "aruco" else None,
        feats_grid=feats_grid_fn(ctx.force_estimator)
        if obs_cfg.needs_grid and obs_cfg.force_source == "feats"
        else None,
    )
    sim_env = SimEvalEnv(env, obs_cfg.needs_tactile_image, camera_size=(w, h))
    wrapped = variant_env(sim_env, info.variant)
    ctrl = env.controller
    scheme = ctrl.scheme
    ctrl.scheme = ENV_SCHEME[info.variant]
    try:
        rec = run_rollout(wrapped, policy, seed, config=rollout_config_for(info, ctx.dt_s, None), obs_fn=adapter)
    finally:
        ctrl.scheme = scheme
    out = dict(sim_env.last_info)
    out.update(
        {
            "success": rec.success,
            "failure": rec.failure,
            "duration_s": rec.duration_s,
            "steps": rec.steps,
            "peak_force_n": float(out.get("peak_force_n", -rec.peak_force_n)),
        }
    )
    return out
