"""The task environment as a trained policy sees it: its observations, its actions, its gripper scheme."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from farm_core.datasets.schema import Variant
from farm_core.errors import ConfigurationError
from farm_core.eval.actions import VariantActionEnv
from farm_core.eval.observation import ObservationConfig
from sim.rig import default_tactile_renderer
from sim.tasks.env import EnvConfig, Scheme, TaskEnv
from sim.tasks.registry import task_entry

#: gripper controller scheme of the environment per variant (vision-only's binary goals arrive as widths)
ENV_SCHEME: dict[str, Scheme] = {
    "farm": "dual",
    "force-aware": "dual",
    "tactile-aware": "width",
    "vision-only": "width",
}


class SimEvalEnv:
    """A :class:`sim.tasks.env.TaskEnv` whose observations carry what the policy's adapter needs.

    Adds ``tactile_image`` (the tactile renderer on the pad's contact, as the recording rig's GelSight twin
    produces it) when ``tactile_image`` is set, and re-renders ``image`` at ``camera_size`` (width, height)
    when the environment renders another size. Keeps the last ``info`` (``last_info``).
    """

    def __init__(self, env: TaskEnv, tactile_image: bool, camera_size: tuple[int, int] | None = None) -> None:
        self.env = env
        self.camera_size = camera_size
        self.renderer: Any = None
        self.last_info: dict[str, Any] = {}
        if tactile_image:
            self.renderer = default_tactile_renderer()
            if self.renderer is None:
                raise ConfigurationError("this policy needs tactile images but the simulator has no tactile renderer")

    def _augment(self, obs: dict[str, Any], info: dict[str, Any]) -> dict[str, Any]:
        self.last_info = info
        if self.renderer is not None:
            obs["tactile_image"] = np.asarray(self.renderer(self.env.world.gel_contact()), dtype=np.uint8)
        if self.camera_size is not None:
            w, h = self.camera_size
            img = obs.get("image")
            if img is None or tuple(np.shape(img)[:2]) != (h, w):
                obs["image"] = self.env.render_wrist(w, h)
        return obs

    def reset(self, *, seed: int | None = None) -> tuple[dict[str, Any], dict[str, Any]]:
        obs, info = self.env.reset(seed=seed)
        return self._augment(obs, info), info

    def step(self, action: np.ndarray) -> tuple[dict[str, Any], float, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        return self._augment(obs, info), reward, terminated, truncated, info

    def close(self) -> None:
        self.env.close()


def gripper_width_limits(env: TaskEnv) -> tuple[float, float]:
    """The (closed, open) widths (m) of the environment's gripper controller: its configured goals, else the
    width map's limits."""
    wm = env.gripper.width_map
    ctrl = env.controller.config
    closed = wm.min_width_m if ctrl.closed_width_m is None else ctrl.closed_width_m
    opened = wm.max_width_m if ctrl.open_width_m is None else ctrl.open_width_m
    return closed, opened


def variant_env(sim_env: SimEvalEnv, variant: Variant) -> VariantActionEnv:
    """``sim_env`` taking ``variant``'s actions (its gripper goals at the controller's widths)."""
    closed, opened = gripper_width_limits(sim_env.env)
    return VariantActionEnv(sim_env, variant, closed, opened, sim_env.env.controller.config.binary_threshold)


def make_env_factory(
    task: str, variant: Variant, obs_cfg: ObservationConfig, dt_s: float, tactile_image: bool | None = None
) -> tuple[Callable[[], VariantActionEnv], dict[str, Any]]:
    """An environment factory for ``task`` as a ``variant`` policy sees it, and the ArUco configuration
    of its wrist camera (``"aruco"``) and the gripper's width limits (``"width_limits_m"``).
    ``tactile_image``: render tactile images (default: when the observation needs them)."""
    entry = task_entry(task)
    w, h = obs_cfg.camera_size
    env_cfg = EnvConfig(
        control_period_s=dt_s,
        image_size=(w, h),
        render_images=True,
        tactile_grid=obs_cfg.needs_grid and obs_cfg.force_source == "gt",
        scheme=ENV_SCHEME[variant],
    )
    facts: dict[str, Any] = {}
    with_tactile = obs_cfg.needs_tactile_image if tactile_image is None else tactile_image

    def factory() -> VariantActionEnv:
        env = TaskEnv(entry.make_task(), env_cfg)
        facts["width_limits_m"] = gripper_width_limits(env)
        return variant_env(SimEvalEnv(env, with_tactile), variant)

    probe = factory()
    facts["aruco"] = probe.env.env.world.aruco_width_config(w, h)
    probe.close()
    return factory, facts
