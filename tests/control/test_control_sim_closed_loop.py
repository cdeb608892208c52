"""The dual-mode controller closing the loop on the MuJoCo rig (sim.tasks), not only the analytic spring model."""

from __future__ import annotations

import numpy as np
import pytest

from farm_core.control.dual_mode import GripperMode


def test_grape_grasp_holds_the_target_force_in_mujoco() -> None:
    env_mod = pytest.importorskip("sim.tasks.env")
    grape_mod = pytest.importorskip("sim.tasks.grape")
    experts_grape = pytest.importorskip("sim.experts.grape")
    experts_base = pytest.importorskip("sim.experts.base")

    env = env_mod.TaskEnv(grape_mod.GrapeTask(), env_mod.EnvConfig(render_images=False, tactile_grid=False))
    expert = experts_grape.GrapeExpert()
    target = expert.config.grip_force_n
    forces: list[float] = []
    modes: list[str] = []

    def record(e: object, obs: dict[str, object]) -> None:
        forces.append(float(obs["force_z_n"]))  # type: ignore[arg-type]
        modes.append(env.controller.mode.value)

    out = experts_base.run_expert_episode(env, expert, 0, record)
    f = np.asarray(forces)
    in_force = np.asarray(modes) == GripperMode.FORCE.value
    assert in_force.sum() > 25, "the controller never held the grape in force mode"
    # after the first second of force control the force sits at the target (FEATS sign, N)
    held = f[in_force][25:]
    assert abs(held.mean() - target) < 0.1, (held.mean(), target)
    assert held.min() > target - 0.3  # no crushing overshoot while holding
    assert out["success"], out
