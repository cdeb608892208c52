"""The experts' first aim: off by a per-episode error across the approach axis, then aligned by sight."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest

from sim.experts.base import AIM_ERROR_M, Expert, run_expert_episode
from sim.experts.grape import GrapeExpert
from sim.experts.plant import PlantExpert
from sim.tasks.env import EnvConfig, TaskEnv
from sim.tasks.grape import GrapeTask


@pytest.fixture(scope="module")
def env() -> Iterator[TaskEnv]:
    e = TaskEnv(GrapeTask(), EnvConfig(render_images=False, tactile_grid=False))
    yield e
    e.close()


def _phases(env: TaskEnv, expert: Expert, seed: int) -> tuple[dict[str, Any], list[tuple[str, np.ndarray]]]:
    """Run one expert episode; the (phase, commanded position) after every step."""
    seen: list[tuple[str, np.ndarray]] = []

    def frame(_env: TaskEnv, _obs: dict[str, Any]) -> None:
        if expert.cmd is not None:
            seen.append((expert.phase, expert.cmd.pos.copy()))

    out = run_expert_episode(env, expert, seed, frame_cb=frame)
    return out, seen


def test_the_aim_error_is_the_seeds_bounded_and_across_the_approach_axis() -> None:
    from sim.experts.base import top_down
    from sim.experts.plant import SIDE_GRASP_R

    a, b = GrapeExpert(), GrapeExpert()
    draws = [a._draw_aim(s) for s in range(200)]
    assert all(np.linalg.norm(d) <= 1.0 for d in draws)
    assert np.allclose(a._draw_aim(7), b._draw_aim(7)) and not np.allclose(a._draw_aim(7), a._draw_aim(8))
    assert np.std([d[0] for d in draws]) > 0.3  # spread over the disc, not a fixed offset
    for R in (top_down(0.3), SIDE_GRASP_R):
        a._aim_unit = np.array([0.6, -0.8])
        moved = a.aimed(np.zeros(3), R)
        assert np.linalg.norm(moved) == pytest.approx(AIM_ERROR_M)
        assert abs(float(moved @ R[:, 2])) < 1e-12  # never along the approach axis
    # without an aim error the expert reaches straight for the object
    assert np.allclose(GrapeExpert(aim_error_m=0.0).aimed(np.ones(3), top_down()), np.ones(3))


def test_the_grape_expert_reaches_off_centre_then_aligns_above_the_grape(env: TaskEnv) -> None:
    expert = GrapeExpert()
    out, seen = _phases(env, expert, seed=3)
    assert out["success"], out
    # the phase a frame shows is the one the step ended in: the first "align" frame holds the aimed point,
    # the first "descend" frame the aligned one
    aimed = next(p for phase, p in seen if phase == "align")
    descend = [p for phase, p in seen if phase == "descend"]
    off = float(np.linalg.norm((aimed - descend[0])[:2]))
    expected = float(np.linalg.norm(expert._aim_unit)) * AIM_ERROR_M
    assert expected > 0.005 and off == pytest.approx(expected, abs=0.003)
    assert np.allclose(descend[-1][:2], descend[0][:2], atol=1e-3)  # then straight down onto the grape


def test_the_plant_expert_aligns_before_its_approach() -> None:
    from sim.tasks.plant import PlantTask

    plant_env = TaskEnv(PlantTask(), EnvConfig(render_images=False, tactile_grid=False))
    try:
        out, seen = _phases(plant_env, PlantExpert(), seed=4)
    finally:
        plant_env.close()
    assert out["success"], out
    order = [phase for i, (phase, _) in enumerate(seen) if i == 0 or seen[i - 1][0] != phase]
    assert order.index("pregrasp") < order.index("align") < order.index("approach")
