"""Data-parallel training: ``farm train`` under ``torchrun --nproc-per-node 2`` (gloo, two CPU processes at
batch B) trains the same run as one process at batch 2B, writes its outputs once, and resumes."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest
import torch
from torch.utils.data import RandomSampler

from farm_core.datasets.schema import ACTION, STATE, Stats, variant_schema
from farm_core.errors import ConfigurationError
from farm_core.policy.config import policy_config_from_features
from farm_core.policy.data import write_synthetic_dataset
from farm_core.policy.diffusion import DiffusionPolicy
from farm_core.policy.distributed import SINGLE, DistributedContext, ShardedBatchSampler, context_from_env
from farm_core.policy.train import crop_images, draw_step, step_generator

REPO = Path(__file__).resolve().parents[2]
TINY: dict[str, Any] = {
    "tiny_channels": (8, 16),
    "spatial_softmax_num_keypoints": 4,
    "down_dims": (16, 32, 64),
    "diffusion_step_embed_dim": 16,
}


pytestmark = pytest.mark.usefixtures("one_thread")


def _policy(variant: str = "vision-only", **overrides: Any) -> DiffusionPolicy:
    feats = variant_schema(variant).features
    cfg = policy_config_from_features(variant, feats, "smoke", **{**TINY, **overrides})
    stats = {}
    for name, spec in feats.items():
        d = int(spec.shape[-1])
        stats[name] = Stats(min=[-2.0] * d, max=[3.0] * d, mean=[0.4] * d, std=[0.2] * d)
    torch.manual_seed(0)
    return DiffusionPolicy(cfg, stats)


def _batch(policy: DiffusionPolicy, b: int, seed: int = 0) -> dict[str, torch.Tensor]:
    cfg = policy.config
    g = torch.Generator().manual_seed(seed)
    batch = {n: torch.rand(b, cfg.n_obs_steps, *cfg.image_shape, generator=g) for n in cfg.image_features}
    batch[STATE] = torch.rand(b, cfg.n_obs_steps, cfg.state_dim, generator=g)
    batch[ACTION] = torch.rand(b, cfg.horizon, cfg.action_dim, generator=g)
    return batch


# ----------------------------------------------------------------------------------------------- pieces
def test_context_comes_from_the_torchrun_environment() -> None:
    assert context_from_env({}) is SINGLE and not SINGLE.enabled and SINGLE.is_main
    ctx = context_from_env({"WORLD_SIZE": "4", "RANK": "3", "LOCAL_RANK": "1"})
    assert (ctx.world_size, ctx.rank, ctx.local_rank, ctx.enabled, ctx.is_main) == (4, 3, 1, True, False)
    assert ctx.rows(5) == slice(15, 20)
    for bad in ({"WORLD_SIZE": "two"}, {"WORLD_SIZE": "2", "RANK": "2"}):
        with pytest.raises(ConfigurationError):
            context_from_env(bad)


def test_shards_partition_the_one_process_batches() -> None:
    def batches(world: int, rank: int, b: int) -> list[list[int]]:
        sampler = RandomSampler(
            range(50), replacement=True, num_samples=7 * b * world, generator=torch.Generator().manual_seed(3)
        )
        return list(ShardedBatchSampler(sampler, b, DistributedContext(world, rank, rank)))

    one = batches(1, 0, 6)
    shards = [batches(3, r, 2) for r in range(3)]
    assert len(one) == 7 and all(len(s) == 7 for s in shards)
    assert [[i for s in shards for i in s[k]] for k in range(7)] == one


def test_step_draws_of_a_shard_are_its_rows_of_the_global_draws() -> None:
    cfg = _policy().config
    whole = draw_step(cfg, step_generator(0, 5), 6, slice(0, 6), (96, 96))
    part = draw_step(cfg, step_generator(0, 5), 6, slice(2, 4), (96, 96))
    assert torch.equal(part.noise, whole.noise[2:4]) and torch.equal(part.timesteps, whole.timesteps[2:4])
    (name,) = cfg.image_features
    assert all(torch.equal(p, w[2:4]) for p, w in zip(part.crops[name], whole.crops[name], strict=True))
    assert len({step_generator(seed, step).initial_seed() for seed in (0, 1) for step in (5, 6)}) == 4


def test_the_trainers_loss_is_compute_loss_with_the_same_draws() -> None:
    """The trainer draws noise and timesteps itself (so that shards get their rows of the global draws);
    with the draws compute_loss makes, its loss is compute_loss's. If this fails, compute_loss changed:
    change :meth:`DiffusionPolicy.loss_with_draws` with it."""
    cases: list[dict[str, Any]] = [{}, {"prediction_type": "sample", "do_mask_loss_for_padding": True}]
    for overrides in cases:
        policy = _policy(**overrides).eval()  # centre crop: no randomness inside the policy
        batch = _batch(policy, 3)
        batch["action_is_pad"] = torch.arange(policy.config.horizon).expand(3, -1) > 20
        draws = draw_step(policy.config, torch.Generator().manual_seed(1), 3, slice(0, 3), None)
        with torch.no_grad():
            ours = policy.loss_with_draws(batch, draws.noise, draws.timesteps)
            theirs = policy.compute_loss(batch, generator=torch.Generator().manual_seed(1))
        torch.testing.assert_close(ours, theirs, rtol=0, atol=0)


def test_pre_cropped_images_leave_no_randomness_in_the_policy() -> None:
    policy = _policy().train()
    cfg = policy.config
    batch = _batch(policy, 2)
    draws = draw_step(cfg, step_generator(0, 0), 2, slice(0, 2), cfg.image_shape[1:])
    cropped = crop_images(batch, draws, cfg.crop_shape)
    (name,) = cfg.image_features
    top, left = draws.crops[name]
    t, lf = int(top[1, 0]), int(left[1, 0])
    assert torch.equal(
        cropped[name][1, 0], batch[name][1, 0, :, t : t + cfg.crop_shape[0], lf : lf + cfg.crop_shape[1]]
    )
    losses = []
    for seed in (1, 2):
        torch.manual_seed(seed)  # the global RNG the encoder's own random crop would use
        with torch.no_grad():
            losses.append(policy.loss_with_draws(cropped, draws.noise, draws.timesteps))
    assert torch.equal(losses[0], losses[1])


# ------------------------------------------------------------------------------------ two processes
def _torchrun_train(args: list[str]) -> dict[str, Any]:
    env = {k: v for k, v in os.environ.items() if k not in ("WORLD_SIZE", "RANK", "LOCAL_RANK", "MASTER_PORT")}
    env["OMP_NUM_THREADS"] = "1"  # two processes on two cores
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2"]
    proc = subprocess.run(
        [*cmd, "-m", "app.cli.main", "train", *args],
        cwd=REPO,
        env=env,
        capture_output=True,
        text=True,
        timeout=180,
    )
    assert proc.returncode == 0, proc.stderr[-4000:]
    results = [line for line in proc.stdout.splitlines() if line.startswith("{")]
    assert len(results) == 1, proc.stdout  # rank 0 alone reports
    out: dict[str, Any] = json.loads(results[0])
    return out


def _losses(out: Path) -> list[tuple[int, float]]:
    return [(r["step"], r["loss"]) for r in map(json.loads, (out / "metrics.jsonl").read_text().splitlines())]


def test_two_processes_train_as_one_at_the_doubled_batch_and_resume(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from app.cli.main import main

    ds = write_synthetic_dataset(tmp_path / "ds", "vision-only", 2, 12, seed=1)
    base = ["--variant", "vision-only", "--dataset", str(ds), "--device", "cpu", "--log-every", "1"]
    base += ["--no-progress", "--json", "--seed", "3"]
    ddp, one = tmp_path / "ddp", tmp_path / "one"
    first = _torchrun_train([*base, "--out", str(ddp), "--steps", "3", "--batch-size", "2"])
    assert (first["world_size"], first["batch_size"], first["global_batch_size"], first["step"]) == (2, 2, 4, 3)
    second = _torchrun_train([*base, "--out", str(ddp), "--steps", "5", "--batch-size", "2"])
    assert second["start_step"] == 3 and second["step"] == 5
    assert second["resumed_from"].endswith("step-0000003")
    for steps in ("3", "5"):  # the same run in one process at batch 4, interrupted at the same step
        assert main(["train", *base, "--out", str(one), "--steps", steps, "--batch-size", "4"]) == 0
    capsys.readouterr()

    ddp_losses, one_losses = _losses(ddp), _losses(one)
    assert [s for s, _ in ddp_losses] == [1, 2, 3, 4, 5]  # one writer: no record twice
    assert [s for s, _ in one_losses] == [1, 2, 3, 4, 5]
    for (_, a), (_, b) in zip(ddp_losses, one_losses, strict=True):
        assert a == pytest.approx(b, rel=1e-3)
    checkpoints = ddp / "checkpoints"
    assert sorted(p.name for p in checkpoints.iterdir()) == ["LATEST", "step-0000003", "step-0000005"]
    assert json.loads((ddp / "train_result.json").read_text())["world_size"] == 2
