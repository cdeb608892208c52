"""Plant insertion in simulation: each success and failure criterion, driven by scripted actions."""

from __future__ import annotations

from collections.abc import Iterator

import pytest

from sim.experts.base import run_expert_episode
from sim.experts.plant import PlantExpert, PlantExpertConfig
from sim.tasks.env import EnvConfig, TaskEnv
from sim.tasks.plant import PlantTask


@pytest.fixture(scope="module")
def env() -> Iterator[TaskEnv]:
    e = TaskEnv(PlantTask(), EnvConfig(render_images=False, tactile_grid=False))
    yield e
    e.close()


def test_expert_plants_upright_and_deep_enough(env: TaskEnv) -> None:
    out = run_expert_episode(env, PlantExpert(), seed=1000)
    assert out["success"], out
    p = env.privileged()
    assert isinstance(env.task, PlantTask)
    assert p["depth_m"] >= env.task.config.min_depth_m
    assert p["tilt_deg"] < env.task.config.max_tilt_deg
    assert out["peak_force_n"] > 4.0  # the soil needs a firm grip


def test_weak_grip_slips_while_inserting(env: TaskEnv) -> None:
    out = run_expert_episode(env, PlantExpert(config=PlantExpertConfig(grip_force_n=-1.5)), seed=1000)
    assert out["failure"] == "slipped", out


def test_shallow_insertion_is_not_inserted(env: TaskEnv) -> None:
    out = run_expert_episode(env, PlantExpert(config=PlantExpertConfig(insert_depth_m=0.012)), seed=1000)
    assert out["failure"] == "not_inserted", out


def test_inserted_at_an_angle_is_tilted(env: TaskEnv) -> None:
    out = run_expert_episode(env, PlantExpert(config=PlantExpertConfig(tilt_deg=15.0)), seed=1000)
    assert out["failure"] == "tilted", out
    assert env.privileged()["tilt_deg"] >= 10.0


def test_stem_against_the_rim_fails(env: TaskEnv) -> None:
    out = run_expert_episode(env, PlantExpert(config=PlantExpertConfig(pot_offset_m=0.055)), seed=1000)
    assert out["failure"] == "tilted" and "rim" in out["detail"], out


def test_full_close_holds_the_plant(env: TaskEnv) -> None:
    out = run_expert_episode(env, PlantExpert(binary=True), seed=1001)
    assert out["success"], out  # a strong (binary) grip is enough for the plant, as on the real robot
