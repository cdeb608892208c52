"""run_rollouts on the spring grasp task (the Gymnasium-style protocol) and the evaluation folder."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from farm_core.control.actions import ActionLayout
from farm_core.control.scripted import GoToPolicy
from farm_core.errors import ConfigurationError
from farm_core.eval.report import write_evaluation
from farm_core.eval.rollouts import RolloutConfig, run_rollouts, summarize
from farm_core.eval.spring_grasp_task import SpringGraspEnv


def _policy(env: SpringGraspEnv, **kw: Any) -> GoToPolicy:
    return GoToPolicy(ActionLayout.for_variant(env.variant), env.T_start, **kw)


def test_force_controlled_grasp_succeeds_and_binary_grasp_crushes() -> None:
    env = SpringGraspEnv("farm")
    recs = run_rollouts(lambda: env, _policy(env, width_m=0.016, force_n=-4.0), n=4, seed=0)
    assert [r.success for r in recs] == [True] * 4
    assert all(r.failure is None and r.terminated for r in recs)
    for r in recs:
        assert len(r.force_n) == r.steps + 1 and r.force_t_s[-1] == pytest.approx(r.duration_s)
        assert -10.0 < r.peak_force_n < -2.0
        assert r.force_n[-1] == pytest.approx(-4.0, abs=2.0)

    env_v = SpringGraspEnv("vision-only")
    recs_v = run_rollouts(lambda: env_v, _policy(env_v, closed=1.0), n=3, seed=0)
    assert not any(r.success for r in recs_v)
    assert {r.failure for r in recs_v} == {"crushed"}
    assert all(r.peak_force_n < -10.0 for r in recs_v)

    s = summarize(recs, demo_forces=[r.force_n for r in recs])
    assert s.success_rate == 1.0 and s.w1_n == pytest.approx(0.0, abs=1e-12)
    s_v = summarize(recs_v, demo_forces=[r.force_n for r in recs])
    assert s_v.success_rate == 0.0 and s_v.failures == {"crushed": 3}
    assert s_v.w1_n is not None and s_v.w1_n > 1.0


def test_timeout_and_seeds_are_reproducible() -> None:
    env = SpringGraspEnv("tactile-aware")
    cfg = RolloutConfig(max_steps=30)
    open_policy = _policy(env, width_m=0.08)  # never closes
    recs = run_rollouts(lambda: env, open_policy, n=2, seed=5, config=cfg)
    assert [r.failure for r in recs] == ["timeout", "timeout"]
    assert all(r.steps == 30 and r.truncated for r in recs)
    a = run_rollouts(lambda: env, _policy(env, width_m=0.016), n=3, seed=9)
    b = run_rollouts(lambda: env, _policy(env, width_m=0.016), n=3, seed=9)
    assert [(r.seed, r.success, r.steps, r.force_n) for r in a] == [(r.seed, r.success, r.steps, r.force_n) for r in b]
    with pytest.raises(ConfigurationError):
        run_rollouts(lambda: env, open_policy, n=0, seed=0)


def test_policy_sees_stacked_observations() -> None:
    env = SpringGraspEnv("farm")
    seen: list[dict[str, tuple[int, ...]]] = []

    class Recorder:
        def __init__(self) -> None:
            self.inner = _policy(env, width_m=0.016, force_n=-4.0)

        def predict_chunk(self, obs: dict[str, np.ndarray]) -> np.ndarray:
            seen.append({k: v.shape for k, v in obs.items()})
            return self.inner.predict_chunk(obs)

    run_rollouts(lambda: env, Recorder(), n=1, seed=0)
    assert seen[0] == {
        "observation.image": (2, 96, 96, 3),
        "observation.force_image": (2, 96, 96, 3),
        "observation.state": (2, 11),
    }


def test_write_evaluation_folder(tmp_path: Path) -> None:
    env = SpringGraspEnv("force-aware")
    recs = run_rollouts(lambda: env, _policy(env, width_m=0.016, force_n=-4.0), n=2, seed=1)
    demos = [np.full(30, -4.0), np.full(50, -3.5)]
    summary = write_evaluation(recs, tmp_path, demo_forces=demos, label="force-aware")
    data = json.loads((tmp_path / "summary.json").read_text())
    assert data["success_rate"] == summary.success_rate == 1.0
    assert data["ci95"] == pytest.approx([0.3424, 1.0], abs=1e-4)
    assert data["w1_n"] == pytest.approx(summary.w1_n) and data["w1_n"] > 0
    assert len(data["rollouts"]) == 2 and "force_n" not in data["rollouts"][0]
    for i in range(2):
        for ext in ("json", "csv", "png"):
            assert (tmp_path / "rollouts" / f"rollout_{i:03d}.{ext}").stat().st_size > 0
    assert (tmp_path / "force_ecdf.png").stat().st_size > 1000


def test_default_force_and_time_lookup() -> None:
    from farm_core.eval.rollouts import default_force, env_time_s

    assert default_force({}, {"force_z_n": -3.0}) == -3.0
    # the sim task environment reports the force in the observation: (fx, fy, fz) and the normal part
    assert default_force({"force_n": np.array([0.1, 0.2, -4.0])}, {}) == -4.0
    assert default_force({"force_z_n": np.float64(-2.5), "force_n": np.zeros(3)}, {}) == -2.5
    assert default_force({"image": np.zeros((4, 4, 3))}, {"success": True}) is None
    assert env_time_s({"time_s": 1.25}, 3, 0.1) == 1.25
    assert env_time_s({}, 3, 0.1) == pytest.approx(0.3)
