"""Screw tightening in simulation: tight by feel, early opening, overrun, and lifting the key out."""

from __future__ import annotations

import math
from collections.abc import Iterator

import pytest

from sim.experts.base import run_expert_episode
from sim.experts.screw import ScrewExpert, ScrewExpertConfig
from sim.tasks.env import EnvConfig, TaskEnv
from sim.tasks.screw import ScrewTask

# seed 1000 draws the 60 deg orientation, seed 1001 the 90 deg one (checked below)


@pytest.fixture(scope="module")
def env() -> Iterator[TaskEnv]:
    e = TaskEnv(ScrewTask(), EnvConfig(render_images=False, tactile_grid=False))
    yield e
    e.close()


@pytest.mark.parametrize("seed", [1000, 1001])
def test_expert_feels_the_screw_tight_in_both_orientations(env: TaskEnv, seed: int) -> None:
    out = run_expert_episode(env, ScrewExpert(), seed=seed)
    assert out["success"], out
    p = env.privileged()
    assert p["params"]["orientation"] == (0.0 if seed == 1000 else 1.0)
    assert math.degrees(p["angle_rad"]) >= p["params"]["tight_deg"]
    assert p["engaged"]


def test_turning_past_tight_trips_the_safety_stop(env: TaskEnv) -> None:
    out = run_expert_episode(env, ScrewExpert(binary=True), seed=1000)  # fixed 75 deg turn, tight at ~60
    assert out["failure"] == "safety_stop", out
    assert out["peak_flange_torque_nm"] > env.task.config.ee_torque_limit_nm


def test_opening_before_tight_is_not_tight(env: TaskEnv) -> None:
    out = run_expert_episode(env, ScrewExpert(binary=True), seed=1001)  # fixed 75 deg turn, tight at ~90
    assert out["failure"] == "not_tight", out


def test_lifting_the_key_disengages_it(env: TaskEnv) -> None:
    out = run_expert_episode(env, ScrewExpert(config=ScrewExpertConfig(press_m=-0.01)), seed=1000)
    assert out["failure"] == "disengaged", out
    assert not env.privileged()["engaged"]
