"""Grape picking in simulation: success by feel, crushing by a full close, slipping by a weak grip."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import pytest

from sim.experts.base import run_expert_episode
from sim.experts.grape import GrapeExpert, GrapeExpertConfig
from sim.tasks.env import EnvConfig, TaskEnv
from sim.tasks.grape import CRUSHED_RGBA, GRAPE_RGBA, GrapeConfig, GrapeTask


def grape_task(env: TaskEnv) -> GrapeTask:
    assert isinstance(env.task, GrapeTask)
    return env.task


@pytest.fixture(scope="module")
def env() -> Iterator[TaskEnv]:
    e = TaskEnv(GrapeTask(), EnvConfig(render_images=False, tactile_grid=False))
    yield e
    e.close()


def test_expert_puts_the_grape_intact_in_the_bowl(env: TaskEnv) -> None:
    out = run_expert_episode(env, GrapeExpert(), seed=1000)
    assert out["success"] and out["failure"] is None, out
    p = env.privileged()
    assert not p["crushed"] and not p["attached"]
    # the grip stayed inside the window: above what it takes to pull the grape off, below the crush force
    assert p["params"]["detach_force_n"] / (2 * p["params"]["friction"]) < out["peak_force_n"]
    assert out["peak_force_n"] < p["params"]["crush_force_n"]
    assert np.allclose(env.world.model.geom_rgba[grape_task(env).grape_geom], GRAPE_RGBA)


def test_full_close_crushes_the_grape_visibly(env: TaskEnv) -> None:
    out = run_expert_episode(env, GrapeExpert(binary=True), seed=1000)
    assert not out["success"] and out["failure"] == "crushed", out
    assert out["peak_force_n"] > 2.5
    m = env.world.model
    g = grape_task(env).grape_geom
    r = env.privileged()["radius_m"]
    assert np.allclose(m.geom_rgba[g], CRUSHED_RGBA)
    assert m.geom_size[g].min() < 0.6 * r  # flattened along the pinch axis


def test_weak_grip_slips_off_the_grape(env: TaskEnv) -> None:
    out = run_expert_episode(env, GrapeExpert(config=GrapeExpertConfig(grip_force_n=-0.6)), seed=1000)
    assert out["failure"] == "slipped", out
    assert env.privileged()["attached"], "a weak grip must not pull the grape off the toothpick"


def test_doing_nothing_times_out() -> None:
    env = TaskEnv(GrapeTask(GrapeConfig(max_duration_s=0.4)), EnvConfig(render_images=False, tactile_grid=False))
    obs, _ = env.reset(seed=3)
    hold = np.concatenate([obs["pose"], [0.08, 0.0]])
    done, n = False, 0
    info: dict[str, object] = {}
    while not done:
        obs, reward, terminated, truncated, info = env.step(hold)
        done = terminated or truncated
        n += 1
    env.close()
    assert truncated and not terminated and reward == 0.0
    assert info["failure"] == "timeout" and info["success"] is False
    assert n == 10  # 0.4 s of 0.04 s steps


def test_crush_threshold_is_configurable() -> None:
    env = TaskEnv(
        GrapeTask(GrapeConfig(crush_force_n=1.2, randomize=False)), EnvConfig(render_images=False, tactile_grid=False)
    )
    out = run_expert_episode(env, GrapeExpert(), seed=0)  # the expert squeezes 1.7 N
    env.close()
    assert out["failure"] == "crushed", out
