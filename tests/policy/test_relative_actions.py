"""Relative action chunks: offsets from the current TCP position inside the policy, absolute outside."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from farm_core.datasets.schema import ACTION, STATE, variant_schema
from farm_core.datasets.training import WindowDataset
from farm_core.errors import ConfigurationError, DataError
from farm_core.policy.checkpoint import load_policy
from farm_core.policy.config import PolicyConfig, policy_config_from_features, train_config_for_preset
from farm_core.policy.data import write_synthetic_dataset
from farm_core.policy.diffusion import DiffusionPolicy
from farm_core.policy.relative import RELATIVE_ACTION, RelativePositions, policy_stats, relative_stats
from farm_core.policy.train import Trainer

pytestmark = pytest.mark.usefixtures("one_thread")


def _small(ds: WindowDataset, **kw: Any) -> PolicyConfig:
    return policy_config_from_features(
        "farm",
        ds.features,
        "cpu",
        tiny_channels=(8, 16),
        down_dims=(16, 32, 64),
        num_inference_steps=2,
        relative_position_actions=True,
        **kw,
    )


def test_offsets_are_taken_from_the_last_observed_position_and_undone_exactly() -> None:
    names = variant_schema("farm").features
    rel = RelativePositions(names[STATE].names, names[ACTION].names)
    state = torch.rand(3, 2, len(names[STATE].names), dtype=torch.float64)
    action = torch.rand(3, 32, len(names[ACTION].names), dtype=torch.float64)
    offsets = rel.to_relative(action, state)
    xyz_a = [list(names[ACTION].names).index(n) for n in "xyz"]
    xyz_s = [list(names[STATE].names).index(n) for n in "xyz"]
    assert torch.allclose(offsets[..., xyz_a], action[..., xyz_a] - state[:, -1:, xyz_s])
    others = [i for i in range(action.shape[-1]) if i not in xyz_a]
    assert torch.equal(offsets[..., others], action[..., others])  # width, force, rotation untouched
    assert torch.allclose(rel.to_absolute(offsets, state), action)
    with pytest.raises(ConfigurationError, match="x, y, z"):
        RelativePositions(("width",), names[ACTION].names)


def test_the_statistics_cover_every_windows_offsets(tmp_path: Path) -> None:
    path = write_synthetic_dataset(tmp_path / "ds", "farm", n_episodes=3, steps=20)
    ds = WindowDataset(path, 2, 32, episodes=[0, 2])
    names = ds.features
    stats = relative_stats(ds, names[STATE].names, names[ACTION].names)[RELATIVE_ACTION]
    batch = ds.get_batch(list(range(len(ds))))
    rel = RelativePositions(names[STATE].names, names[ACTION].names).to_relative(batch[ACTION], batch[STATE])
    flat = rel.reshape(-1, rel.shape[-1]).double().numpy()
    assert np.allclose(stats.min, flat.min(axis=0), atol=1e-6) and np.allclose(stats.max, flat.max(axis=0), atol=1e-6)

    # a source without vector access gives the same statistics item by item
    class Items:
        def __len__(self) -> int:
            return len(ds)

        def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
            return ds[i]

    slow = relative_stats(Items(), names[STATE].names, names[ACTION].names)[RELATIVE_ACTION]
    assert np.allclose(slow.max, stats.max, atol=1e-6) and np.allclose(slow.mean, stats.mean, atol=1e-6)
    # offsets span far less than the absolute positions (a chunk moves centimetres, the workspace more)
    x = list(names[ACTION].names).index("x")
    assert stats.max[x] - stats.min[x] < ds.stats[ACTION].max[x] - ds.stats[ACTION].min[x] + 1e-9


def test_a_relative_policy_trains_saves_loads_and_predicts_absolute_targets(tmp_path: Path) -> None:
    path = write_synthetic_dataset(tmp_path / "ds", "farm", n_episodes=2, steps=20)
    ds = WindowDataset(path, 2, 32)
    pcfg = _small(ds)
    with pytest.raises(DataError, match=RELATIVE_ACTION):
        DiffusionPolicy(pcfg, ds.stats)
    tcfg = train_config_for_preset("cpu", steps=3, batch_size=4, save_every=3, warmup_steps=1, val_episodes=0)
    result = Trainer(pcfg, tcfg, ds, tmp_path / "out", device="cpu").run(progress=False)
    assert result.step == 3
    policy = load_policy(tmp_path / "out")
    assert policy.config.relative_position_actions and RELATIVE_ACTION in policy.stats
    assert policy.stats[RELATIVE_ACTION] == policy_stats(pcfg, ds)[RELATIVE_ACTION]
    item = ds[5]
    obs = {n: item[n] for n in (*policy.config.image_features, STATE)}
    chunk = policy.predict_chunk(obs, generator=torch.Generator().manual_seed(0))
    names = list(policy.config.action_names)
    current = item[STATE][-1, [list(policy.config.state_names).index(n) for n in "xyz"]].numpy()
    lo = np.array(policy.stats[RELATIVE_ACTION].min)[[names.index(n) for n in "xyz"]]
    hi = np.array(policy.stats[RELATIVE_ACTION].max)[[names.index(n) for n in "xyz"]]
    # every target lies within the offsets seen in training around the current position: absolute again
    xyz = chunk[:, [names.index(n) for n in "xyz"]]
    assert np.all(xyz >= current + lo - 1e-4) and np.all(xyz <= current + hi + 1e-4)


def test_a_relative_state_conditions_on_motion_not_on_where_the_arm_is(tmp_path: Path) -> None:
    path = write_synthetic_dataset(tmp_path / "ds", "farm", n_episodes=2, steps=20)
    ds = WindowDataset(path, 2, 32)
    pcfg = _small(ds, relative_position_state=True)
    policy = DiffusionPolicy(pcfg, policy_stats(pcfg, ds)).eval()
    batch = ds.get_batch([3, 11])
    names = list(pcfg.state_names)
    xyz = [names.index(n) for n in "xyz"]
    moved = {k: v.clone() for k, v in batch.items()}
    moved[STATE][..., xyz] += torch.tensor([0.05, -0.03, 0.02])  # the whole window 5 cm elsewhere
    assert torch.allclose(policy.normalized_state(batch[STATE]), policy.normalized_state(moved[STATE]), atol=1e-5)
    # the current step's position is the origin, the earlier step holds the motion to it
    rel = policy.relative
    assert rel is not None
    assert torch.allclose(rel.state_to_relative(batch[STATE])[:, -1, xyz], torch.zeros(2, 3))
    assert torch.allclose(
        rel.state_to_relative(batch[STATE])[:, 0, xyz], batch[STATE][:, 0, xyz] - batch[STATE][:, -1, xyz]
    )
    # the fast sampler conditions the same way as the reference path
    from farm_core.policy.fast import FastSampler

    fast = FastSampler(policy)
    assert torch.allclose(
        fast.global_conditioning(batch), policy.global_conditioning(policy.normalize_batch(batch)), atol=1e-5
    )
