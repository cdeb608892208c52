"""A smoke policy completes rollouts on each simulated task through ``farm eval``'s library path."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
import torch

import farm_core.policy.train  # noqa: F401  (before any MuJoCo render: see preload_policy_stack)
from farm_core.eval.experiment import train_policy
from farm_core.policy.data import write_synthetic_dataset

FAILURES = {"crushed", "slipped", "disengaged", "not_inserted", "tilted", "not_tight", "safety_stop", "timeout"}
DT_S = 0.04


@pytest.fixture(scope="module")
def smoke_checkpoints(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """Tiny smoke-preset policies trained for two steps on synthetic datasets (the policy's own smoke path)."""
    torch.set_num_threads(1)
    root = tmp_path_factory.mktemp("smoke_policies")
    out: dict[str, Path] = {}
    for variant in ("farm", "vision-only"):
        ds = write_synthetic_dataset(root / f"ds-{variant}", variant, n_episodes=2, steps=40)
        r = train_policy(ds, root / f"train-{variant}", variant, "smoke", steps=2, batch_size=4, device="cpu")
        assert r["step"] == 2
        out[variant] = root / f"train-{variant}"
    return out


def _check(result: dict[str, object], n: int, max_s: float) -> None:
    assert result["n"] == n
    rate = float(result["success_rate"])  # type: ignore[arg-type]
    lo, hi = result["ci95"]  # type: ignore[misc]
    assert 0.0 <= lo <= rate <= hi <= 1.0
    outcomes = result["outcomes"]
    assert isinstance(outcomes, list) and len(outcomes) == n
    for o in outcomes:
        assert isinstance(o["success"], bool)
        assert o["success"] == (o["failure"] is None)
        assert o["success"] or o["failure"] in FAILURES
        assert o["peak_force_n"] <= 0.0  # FEATS sign
        assert 0 < o["steps"] <= math.ceil(max_s / DT_S)
        assert o["duration_s"] == pytest.approx(o["steps"] * DT_S, abs=1e-6)
    w1 = result["w1_n"]
    assert w1 is None or (math.isfinite(float(w1)) and float(w1) >= 0.0)  # type: ignore[arg-type]


@pytest.mark.parametrize("task", ["grape", "plant", "screw"])
def test_smoke_policy_completes_rollouts_on_each_task(
    task: str, smoke_checkpoints: dict[str, Path], tmp_path: Path
) -> None:
    from sim.evaluation import evaluate_checkpoint

    max_s = 0.4
    res = evaluate_checkpoint(
        smoke_checkpoints["farm"], task, 2, seed=7, out=tmp_path, max_duration_s=max_s, device="cpu"
    )
    d = res.to_dict()
    _check(d, 2, max_s)
    assert d["task"] == task and d["variant"] == "farm" and d["n_demos"] == 2
    assert d["w1_n"] is not None  # the synthetic training dataset has force in its state
    saved = json.loads((tmp_path / "evaluation.json").read_text())
    assert saved["outcomes"] == d["outcomes"]
    # the synthetic demonstrations' force is the simulator's: no estimator on either side
    assert saved["rollout_force"] == "pad (ground truth)" and saved["rollout_force_estimator"] is None
    assert "demos_force_estimator" in saved
    for i in range(2):
        assert (tmp_path / "rollouts" / f"rollout_{i:03d}.json").is_file()
        assert (tmp_path / "rollouts" / f"rollout_{i:03d}.png").stat().st_size > 0
    assert (tmp_path / "force_ecdf.png").stat().st_size > 0


def test_vision_only_policy_runs_the_binary_gripper_and_reports_missing_demos(
    smoke_checkpoints: dict[str, Path], tmp_path: Path
) -> None:
    from sim.evaluation import evaluate_checkpoint

    ckpt = smoke_checkpoints["vision-only"]
    res = evaluate_checkpoint(ckpt, "grape", 1, seed=0, demos=tmp_path / "nowhere", max_duration_s=0.3, device="cpu")
    d = res.to_dict()
    _check(d, 1, 0.3)
    assert d["w1_n"] is None and "does not exist" in d["w1_reason"]


def test_policy_runner_stepped_mode_drops_stale_actions_and_completes(
    smoke_checkpoints: dict[str, Path], tmp_path: Path
) -> None:
    """``farm eval --mode runner``: the policy runner in stepped mode on the MuJoCo task; a chunk released
    0.1 s after its observation loses its first three 0.04 s actions, the rest are executed."""
    from sim.evaluation import evaluate_checkpoint

    res = evaluate_checkpoint(
        smoke_checkpoints["vision-only"],
        "plant",
        1,
        seed=3,
        max_duration_s=0.8,
        device="cpu",
        mode="runner",
        latency_s=0.1,
    )
    d = res.to_dict()
    _check(d, 1, 0.8)
    (stats,) = d["runner"]
    assert stats["chunks"] >= 1 and stats["actions_executed"] > 0
    assert stats["actions_dropped"] >= 3
    assert stats["control_steps"] >= 18  # the gripper loop ran on (nearly) every 25 Hz tactile frame
