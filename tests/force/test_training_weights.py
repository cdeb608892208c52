"""The training loss's channel weights: a channel weighted 0 does not steer the network at all."""

from __future__ import annotations

import numpy as np
import numpy.typing as npt
import pytest
import torch

from farm_core.force.network import FeatsUNet
from farm_core.force.normalization import ForceNormalization
from farm_core.force.training import FeatsTrainConfig, train_feats


def _draw(shear_scale: float) -> object:
    rng = np.random.default_rng(5)
    images = rng.integers(0, 255, (4, 240, 320, 3), dtype=np.uint8)
    grids = np.zeros((4, 3, 24, 32))
    grids[:, 2] = -0.1 * rng.random((4, 24, 32))
    grids[:, :2] = shear_scale * rng.standard_normal((4, 2, 24, 32))

    def draw(n: int) -> tuple[npt.NDArray[np.uint8], npt.NDArray[np.float64]]:
        return images[:n], grids[:n]

    return draw


def _trained(shear_scale: float, weights: tuple[float, float, float]) -> dict[str, torch.Tensor]:
    norm = ForceNormalization((-0.05, -0.05, -0.3), (0.05, 0.05, 0.0))
    torch.manual_seed(0)
    model = FeatsUNet()
    cfg = FeatsTrainConfig(steps=2, batch_size=2, buffer_size=4, channel_weights=weights, warmup_steps=1, threads=2)
    trained, _ = train_feats(_draw(shear_scale), norm, cfg, model=model)  # type: ignore[arg-type]
    return {k: v.detach().clone() for k, v in trained.state_dict().items()}


def test_a_channel_weighted_zero_does_not_change_the_training() -> None:
    quiet = _trained(0.0, (0.0, 0.0, 1.0))
    noisy = _trained(0.05, (0.0, 0.0, 1.0))  # shear targets of pure noise, weighted 0
    for k in quiet:
        torch.testing.assert_close(quiet[k], noisy[k], rtol=0, atol=0)
    counted = _trained(0.05, (1.0, 1.0, 1.0))  # the same noise, weighted: the network follows it
    assert any(not torch.equal(quiet[k], counted[k]) for k in quiet)


def test_channel_weights_are_checked() -> None:
    norm = ForceNormalization((-0.05, -0.05, -0.3), (0.05, 0.05, 0.0))
    with pytest.raises(ValueError, match="channel_weights"):
        train_feats(_draw(0.0), norm, FeatsTrainConfig(steps=1, batch_size=2, channel_weights=(0.0, 0.0, 0.0)))  # type: ignore[arg-type]
