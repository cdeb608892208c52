"""Position state dropout: in training, some windows' observed x, y, z are hidden; never at inference."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from pydantic import ValidationError

from farm_core.datasets.schema import STATE
from farm_core.datasets.training import WindowDataset
from farm_core.policy.config import PolicyConfig, policy_config_from_features
from farm_core.policy.data import write_synthetic_dataset
from farm_core.policy.diffusion import DiffusionPolicy
from farm_core.policy.relative import policy_stats

pytestmark = pytest.mark.usefixtures("one_thread")


def test_hidden_positions_in_training_only(tmp_path: Path) -> None:
    ds = WindowDataset(write_synthetic_dataset(tmp_path / "ds", "farm", n_episodes=2, steps=40), 2, 32)
    pcfg = policy_config_from_features(
        "farm", ds.features, "cpu", tiny_channels=(8, 16), down_dims=(16, 32, 64), position_state_dropout=0.5
    )
    policy = DiffusionPolicy(pcfg, policy_stats(pcfg, ds))
    batch = ds.get_batch(list(range(0, 64)))
    names = list(pcfg.state_names)
    xyz = [names.index(n) for n in "xyz"]
    others = [i for i in range(len(names)) if i not in xyz]

    torch.manual_seed(1)
    policy.train()
    dropped, _ = policy._conditioned(batch)
    full = policy.normalize_batch(batch)[STATE]
    hidden = (dropped[STATE][:, :, xyz] == 0).all(dim=2).all(dim=1)
    kept = torch.isclose(dropped[STATE][:, :, xyz], full[:, :, xyz]).all(dim=2).all(dim=1)
    assert bool((hidden | kept).all())  # a window hides all of its x, y, z or none
    assert 16 < int(hidden.sum()) < 48  # about half of 64 windows
    assert torch.equal(dropped[STATE][:, :, others], full[:, :, others])  # force, width, rotation stay

    policy.eval()
    seen, _ = policy._conditioned(batch)
    assert torch.equal(seen[STATE], full)
    assert torch.isfinite(policy.compute_loss(batch))


def test_a_dropout_of_one_or_more_is_refused() -> None:
    with pytest.raises(ValidationError, match="position_state_dropout"):
        PolicyConfig(position_state_dropout=1.0)
