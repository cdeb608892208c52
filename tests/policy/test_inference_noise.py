"""The sampler's starting noise at inference: scaled by ``inference_noise_scale``; 0 makes a chunk a
function of the observation."""

from __future__ import annotations

from pathlib import Path

import numpy as np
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


def _policy(ds: WindowDataset, scale: float) -> DiffusionPolicy:
    pcfg = policy_config_from_features(
        "farm",
        ds.features,
        "cpu",
        tiny_channels=(8, 16),
        down_dims=(16, 32, 64),
        num_inference_steps=2,
        inference_noise_scale=scale,
    )
    torch.manual_seed(0)
    return DiffusionPolicy(pcfg, policy_stats(pcfg, ds))


def test_the_starting_noise_is_scaled_and_zero_gives_one_chunk_per_observation(tmp_path: Path) -> None:
    ds = WindowDataset(write_synthetic_dataset(tmp_path / "ds", "farm", n_episodes=2, steps=20), 2, 32)
    item = ds[4]
    random_policy, mean_policy = _policy(ds, 1.0), _policy(ds, 0.0)
    obs = {n: item[n] for n in (*random_policy.config.image_features, STATE)}

    g = torch.Generator().manual_seed(3)
    full = random_policy.initial_noise(4, g)
    g = torch.Generator().manual_seed(3)
    half = _policy(ds, 0.5).initial_noise(4, g)
    assert torch.allclose(half, 0.5 * full) and full.std() > 0.5
    assert torch.count_nonzero(mean_policy.initial_noise(4)) == 0

    # the same weights: two calls differ with fresh noise, agree exactly from the mean
    mean_policy.load_state_dict(random_policy.state_dict())
    a, b = random_policy.predict_chunk(obs), random_policy.predict_chunk(obs)
    assert not np.allclose(a, b)
    c, d = mean_policy.predict_chunk(obs), mean_policy.predict_chunk(obs)
    assert np.array_equal(c, d) and np.isfinite(c).all()


def test_a_scale_outside_zero_to_one_is_refused() -> None:
    with pytest.raises(ValidationError, match="inference_noise_scale"):
        PolicyConfig(inference_noise_scale=1.5)
