"""A policy trained on images of another size than 96 px: a zooming centre crop, a finer spatial softmax,
and the evaluation's observations at the size the checkpoint was trained on."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from farm_core.datasets.schema import IMAGE, STATE, FeatureSpec, variant_schema
from farm_core.datasets.store import write_dataset
from farm_core.datasets.training import WindowDataset
from farm_core.errors import ConfigurationError
from farm_core.eval.checkpoints import checkpoint_info
from farm_core.eval.observation import ObservationConfig, PolicyObservationAdapter
from farm_core.policy.checkpoint import load_policy
from farm_core.policy.config import policy_config_from_features, train_config_for_preset
from farm_core.policy.data import synthetic_episodes
from farm_core.policy.train import Trainer
from farm_core.policy.vision import RgbEncoder

pytestmark = pytest.mark.usefixtures("one_thread")

SIDE = 64


def _dataset(tmp_path: Path) -> WindowDataset:
    """The vision-only synthetic episodes with their images resized to SIDE px, as a real store."""
    schema = variant_schema("vision-only")
    features = {
        k: (FeatureSpec(k, "image", (SIDE, SIDE, 3)) if v.kind == "image" else v) for k, v in schema.features.items()
    }
    episodes = synthetic_episodes("vision-only", 2, 12, seed=3)
    for ep in episodes:
        ep[IMAGE] = np.stack([cv2.resize(im, (SIDE, SIDE), interpolation=cv2.INTER_AREA) for im in ep[IMAGE]])
    path = write_dataset(tmp_path / "ds", "vision-only", features, episodes, task="synthetic", overwrite=True)
    return WindowDataset(path, obs_horizon=2, action_horizon=32)


def test_a_policy_on_64_px_images_crops_their_centre_and_evaluates_at_64_px(tmp_path: Path) -> None:
    ds = _dataset(tmp_path)
    overrides = {
        "tiny_channels": (8, 16),
        "tiny_strides": (2, 1),
        "crop_shape": (48, 48),
        "crop_is_random": False,
        "spatial_softmax_num_keypoints": 4,
        "down_dims": (16, 32, 64),
        "diffusion_step_embed_dim": 16,
    }
    pcfg = policy_config_from_features("vision-only", ds.features, "smoke", **overrides)
    assert pcfg.image_shape == (3, SIDE, SIDE)
    result = Trainer(pcfg, train_config_for_preset("smoke", steps=2, batch_size=4), ds, tmp_path / "out").run(
        progress=False
    )
    assert result.step == 2

    policy = load_policy(tmp_path / "out")
    encoder = next(m for m in policy.modules() if isinstance(m, RgbEncoder))
    # 48 px centre crop, a stride-2 then a stride-1 layer: a 24x24 map for the keypoints (12x12 with 2, 2)
    assert (encoder.pool.height, encoder.pool.width) == (24, 24)

    info = checkpoint_info(tmp_path / "out")
    assert info.image_size == SIDE
    adapter = PolicyObservationAdapter(
        ObservationConfig(variant="vision-only", image_size=info.image_size, width_source="gripper")
    )
    rng = np.random.default_rng(0)
    camera = rng.integers(0, 256, (480, 848, 3), dtype=np.uint8)
    step = adapter({"image": camera, "width_m": 0.05, "pose": np.zeros(9)})
    assert step[IMAGE].shape == (SIDE, SIDE, 3)
    obs = {IMAGE: np.stack([step[IMAGE]] * 2), STATE: np.stack([step[STATE]] * 2)}
    chunk = policy.predict_chunk(obs)
    assert chunk.shape == (16, pcfg.action_dim) and np.isfinite(chunk).all()


def test_strides_that_do_not_match_the_layers_are_refused() -> None:
    feats = variant_schema("vision-only").features
    with pytest.raises(ConfigurationError, match="tiny_strides"):
        policy_config_from_features("vision-only", feats, "smoke", tiny_channels=(8, 16), tiny_strides=(2,))
    with pytest.raises(ConfigurationError, match="tiny_strides"):
        policy_config_from_features("vision-only", feats, "smoke", tiny_channels=(8, 16), tiny_strides=(2, 3))


def test_the_cpu_preset_keeps_its_fine_keypoint_map_when_the_layers_are_overridden() -> None:
    feats = variant_schema("farm").features
    assert policy_config_from_features("farm", feats, "cpu").tiny_strides == (2, 2, 1)
    assert policy_config_from_features("farm", feats, "cpu", tiny_channels=(8, 16)).tiny_strides == (2, 1)
    both = policy_config_from_features("farm", feats, "cpu", tiny_channels=(8, 16), tiny_strides=(2, 2))
    assert both.tiny_strides == (2, 2)
