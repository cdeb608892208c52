"""Image following: 0 for a policy blind to its images, a finite slope otherwise; the held-out windows
know their episodes' lengths."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from farm_core.datasets.training import WindowDataset
from farm_core.policy.config import policy_config_from_features
from farm_core.policy.data import write_synthetic_dataset
from farm_core.policy.diffusion import DiffusionPolicy
from farm_core.policy.image_following import N_STEPS, image_following
from farm_core.policy.relative import policy_stats

pytestmark = pytest.mark.usefixtures("one_thread")


def _policy(ds: WindowDataset) -> DiffusionPolicy:
    pcfg = policy_config_from_features(
        "farm", ds.features, "cpu", tiny_channels=(8, 16), down_dims=(16, 32, 64), num_inference_steps=2
    )
    torch.manual_seed(0)
    return DiffusionPolicy(pcfg, policy_stats(pcfg, ds))


def test_a_policy_blind_to_its_images_follows_them_by_zero(tmp_path: Path) -> None:
    path = write_synthetic_dataset(tmp_path / "ds", "farm", n_episodes=5, steps=40)
    held_out = WindowDataset(path, 2, 32, episodes=[1, 2, 4])
    lengths = held_out.sample_episode_lengths()
    assert lengths == [40, 40, 40] and len(held_out) == sum(lengths)
    assert WindowDataset(path, 2, 32).sample_episode_lengths() == [40] * 5

    policy = _policy(held_out)
    seeing = image_following(policy, held_out, lengths)
    assert seeing is not None and np.isfinite(seeing.slope) and seeing.implied_mm > 0
    assert seeing.n_pairs == 6 * min(N_STEPS, 40 - 16 - 2 + 1)  # 3 x 2 ordered pairs per step
    assert policy.training  # back in the mode it came in

    for enc in policy.rgb_encoders:  # an encoder whose output does not depend on the image
        for p in enc.parameters():
            torch.nn.init.zeros_(p)
    blind = image_following(policy, held_out, lengths)
    assert blind is not None and blind.slope == pytest.approx(0.0, abs=1e-6)


def test_no_measure_without_two_episodes(tmp_path: Path) -> None:
    path = write_synthetic_dataset(tmp_path / "ds", "farm", n_episodes=2, steps=40)
    one = WindowDataset(path, 2, 32, episodes=[0])
    assert image_following(_policy(one), one, one.sample_episode_lengths()) is None
