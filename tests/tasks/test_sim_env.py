"""The task environment: observations, actions, randomisation and determinism under a seed."""

from __future__ import annotations

import numpy as np
import pytest

from farm_core.datasets.schema import ACTION_NAMES
from farm_core.errors import ConfigurationError
from sim.experts.base import run_expert_episode
from sim.experts.grape import GrapeExpert
from sim.tasks import TASK_NAMES, make_task
from sim.tasks.base import FAILURES
from sim.tasks.env import EnvConfig, TaskEnv
from sim.tasks.grape import GrapeTask
from sim.world_config import WorldConfig


def test_observation_has_every_stream_the_rig_produces() -> None:
    env = TaskEnv(GrapeTask(), EnvConfig(image_size=(96, 96), tactile_image=True))
    obs, info = env.reset(seed=5)
    assert obs["image"].shape == (96, 96, 3) and obs["image"].dtype == np.uint8
    assert obs["image"].std() > 5  # a real render, not a blank frame
    assert obs["tactile_grid"].shape == (3, 24, 32)
    assert obs["pose"].shape == (9,) and obs["state"].shape == (11,)
    assert obs["T_world_ee"].shape == (4, 4)
    assert 0.0 < obs["width_m"] <= 0.09
    assert info["time_s"] == 0.0 and "success" not in info
    # squeeze on the grape: the dense grid sums to the pad force, negative normal when pressing
    expert = GrapeExpert()
    expert.reset(env, obs)
    while expert.phase != "lift":
        obs, _, terminated, truncated, info = env.step(expert.act(obs, info))
        assert not (terminated or truncated)
    grid = obs["tactile_grid"]
    assert obs["force_z_n"] < -1.0
    assert grid[2].sum() == pytest.approx(obs["force_n"][2], rel=0.05, abs=0.05)
    assert (grid[2] < 0).sum() > 4
    assert obs["tactile_image"].shape == (240, 320, 3) and obs["tactile_image"].dtype == np.uint8
    env.close()


def test_action_must_be_the_11_dim_farm_action() -> None:
    env = TaskEnv(GrapeTask(), EnvConfig(render_images=False, tactile_grid=False))
    env.reset(seed=0)
    assert len(ACTION_NAMES["farm"]) == 11
    with pytest.raises(ConfigurationError):
        env.step(np.zeros(9))
    with pytest.raises(ConfigurationError):
        env.step(np.full(11, np.nan))
    env.close()


def _trace(env: TaskEnv, seed: int) -> tuple[list[float], dict[str, object]]:
    forces: list[float] = []
    out = run_expert_episode(env, GrapeExpert(), seed, lambda e, o: forces.append(float(o["force_z_n"])))
    return forces, out


def test_same_seed_same_episode_different_seed_different_scene() -> None:
    env = TaskEnv(GrapeTask(), EnvConfig(render_images=False, tactile_grid=False))
    f1, o1 = _trace(env, 1234)
    p1 = env.privileged()["params"]
    f2, o2 = _trace(env, 1234)
    p2 = env.privileged()["params"]
    assert f1 == f2 and o1["duration_s"] == o2["duration_s"] and p1 == p2
    env.reset(seed=1235)
    p3 = env.privileged()["params"]
    assert p3 != p1
    env.close()


@pytest.mark.parametrize("name", TASK_NAMES)
def test_randomisation_stays_within_its_ranges(name: str) -> None:
    task = make_task(name)
    env = TaskEnv(task, EnvConfig(render_images=False, tactile_grid=False))
    params = []
    for seed in range(6):
        env.reset(seed=seed)
        params.append(env.privileged()["params"])
    env.close()
    keys = [k for k in params[0] if k.endswith(("_x", "_y")) or k in ("x", "y")]
    assert keys
    for k in keys:
        vals = np.array([p[k] for p in params])
        assert vals.std() > 0.002  # objects move by centimetres ...
        assert np.ptp(vals) <= 2 * 0.02 + 1e-9  # ... within a few
    assert set(FAILURES) >= {"crushed", "slipped", "disengaged", "not_inserted", "tilted", "not_tight"}


def test_binary_scheme_drives_the_gripper_open_and_closed() -> None:
    env = TaskEnv(GrapeTask(), EnvConfig(render_images=False, tactile_grid=False, scheme="binary"))
    out = run_expert_episode(env, GrapeExpert(binary=True), seed=1000)
    env.close()
    assert out["failure"] == "crushed", out


@pytest.mark.parametrize("profile_ticks_s", [WorldConfig().gripper_profile_velocity_ticks_s, 4000.0])
def test_gripper_width_follows_the_xl430_profile_velocity(profile_ticks_s: float) -> None:
    """The width action is reached at the simulated XL430's Profile Velocity (a world setting), not at once."""
    world = WorldConfig(gripper_profile_velocity_ticks_s=profile_ticks_s)
    env = TaskEnv(GrapeTask(), EnvConfig(render_images=False, tactile_grid=False, world=world))
    obs, _ = env.reset(seed=0)
    open_m = obs["width_m"]
    action = np.concatenate([obs["pose"], [0.05, 0.0]])
    obs, *_ = env.step(action)
    speed_m_s = profile_ticks_s / abs(env.world.true_width_map.ticks_per_m)
    assert 0.0 < open_m - obs["width_m"] <= speed_m_s * env.config.control_period_s + 0.0005
    assert env.world.gripper_goal_ticks() == env.gripper.width_map.ticks(0.05)  # the goal itself is sent at once
    for _ in range(15):
        obs, *_ = env.step(action)
    assert obs["width_m"] == pytest.approx(0.05, abs=0.002)
    env.close()
