"""The eval observation adapter produces exactly the dataset's features, as the dataset builder makes them."""

from __future__ import annotations

import numpy as np
import pytest

import farm_core.policy.train  # noqa: F401  (before any MuJoCo render: see preload_policy_stack)
from farm_core.datasets import build
from farm_core.datasets.images import resize_area, wrist_image
from farm_core.datasets.schema import ACTION, FORCE_IMAGE, IMAGE, STATE, TACTILE_IMAGE, VARIANTS, variant_schema
from farm_core.errors import ConfigurationError, DataError
from farm_core.eval.actions import VariantActionEnv
from farm_core.eval.observation import (
    CAMERA_JPEG_QUALITY,
    TACTILE_JPEG_QUALITY,
    ObservationConfig,
    PolicyObservationAdapter,
)
from farm_core.recording.channels import decode_jpeg, encode_jpeg
from farm_core.recording.recorder_config import RecorderConfig


def _fake_obs(rng: np.random.Generator, t_ns: int = 0, width_m: float = 0.02) -> dict[str, object]:
    grid = np.zeros((3, 24, 32))
    grid[2, 8:16, 10:20] = -0.05  # 80 cells x -0.05 N = -4 N pressing
    grid[0, 8:16, 10:20] = 0.01
    pose = np.array([0.4, 0.0, 0.2, 1.0, 0.0, 0.0, 0.0, 1.0, 0.0])
    return {
        "image": rng.integers(0, 256, (480, 848, 3), dtype=np.uint8),
        "tactile_image": rng.integers(0, 256, (240, 320, 3), dtype=np.uint8),
        "tactile_grid": grid,
        "pose": pose,
        "width_m": width_m,
        "t_ns": t_ns,
    }


def test_recorder_qualities_are_the_ones_the_adapter_uses() -> None:
    cfg = RecorderConfig()
    assert (cfg.jpeg_quality_camera, cfg.jpeg_quality_tactile) == (CAMERA_JPEG_QUALITY, TACTILE_JPEG_QUALITY)


@pytest.mark.parametrize("variant", VARIANTS)
def test_adapter_matches_the_builder_feature_by_feature(variant: str) -> None:
    rng = np.random.default_rng(3)
    obs = _fake_obs(rng)
    adapter = PolicyObservationAdapter(ObservationConfig(variant, width_source="gripper"))  # type: ignore[arg-type]
    out = adapter(obs)
    specs = {k: v for k, v in variant_schema(variant).features.items() if k != ACTION}
    assert set(out) == set(specs)
    for name, spec in specs.items():
        assert out[name].shape == spec.shape, name
        assert out[name].dtype == (np.uint8 if spec.kind == "image" else np.float32), name
    # the builder's own pipeline on the recorder's JPEG round trip
    cam = decode_jpeg(encode_jpeg(obs["image"], RecorderConfig().jpeg_quality_camera))  # type: ignore[arg-type]
    np.testing.assert_array_equal(out[IMAGE], resize_area(cam, 96))
    if FORCE_IMAGE in out:
        np.testing.assert_array_equal(out[FORCE_IMAGE], resize_area(build._force_image_fn()(obs["tactile_grid"]), 96))
    if TACTILE_IMAGE in out:
        tac = decode_jpeg(encode_jpeg(obs["tactile_image"], RecorderConfig().jpeg_quality_tactile))  # type: ignore[arg-type]
        np.testing.assert_array_equal(out[TACTILE_IMAGE], resize_area(tac, 96))
    names = specs[STATE].names
    state = dict(zip(names, out[STATE].tolist(), strict=True))
    assert state["x"] == pytest.approx(0.4) and state["r11"] == pytest.approx(1.0)
    if "force_z" in state:
        assert state["force_z"] == pytest.approx(-4.0, abs=1e-5)  # FEATS sign: pressing is negative
    if "width" in state:
        assert state["width"] == pytest.approx(0.02)
    if "gripper_closed" in state:
        assert state["gripper_closed"] == 1.0  # 20 mm < the 30 mm threshold
        assert adapter(_fake_obs(rng, t_ns=1, width_m=0.05))[STATE][0] == 0.0


def test_adapter_zooms_the_wrist_frame_as_the_dataset_recorded() -> None:
    obs = _fake_obs(np.random.default_rng(4))
    cam = decode_jpeg(encode_jpeg(obs["image"], RecorderConfig().jpeg_quality_camera))  # type: ignore[arg-type]
    zoomed = PolicyObservationAdapter(ObservationConfig("vision-only", width_source="gripper", camera_zoom=2.0))(obs)
    np.testing.assert_array_equal(zoomed[IMAGE], wrist_image(cam, 96, 2.0))
    h, w = cam.shape[:2]
    centre = cam[h // 4 : h // 4 + h // 2, w // 4 : w // 4 + w // 2]
    np.testing.assert_array_equal(zoomed[IMAGE], resize_area(np.ascontiguousarray(centre), 96))
    with pytest.raises(ConfigurationError, match="camera_zoom"):
        ObservationConfig("vision-only", camera_zoom=0.0)


def test_adapter_refuses_wrong_camera_size_and_missing_inputs() -> None:
    rng = np.random.default_rng(0)
    adapter = PolicyObservationAdapter(ObservationConfig("farm", width_source="gripper"))
    small = dict(_fake_obs(rng), image=np.zeros((96, 96, 3), np.uint8))
    with pytest.raises(DataError, match="recording size"):
        adapter(small)
    with pytest.raises(DataError, match="tactile_grid"):
        adapter(dict(_fake_obs(rng), tactile_grid=None))


def test_variant_actions_become_the_environment_action() -> None:
    pose = [0.4, 0.0, 0.2, 1.0, 0.0, 0.0, 0.0, 1.0, 0.0]
    env = VariantActionEnv(None, "vision-only", closed_width_m=0.001, open_width_m=0.09)
    assert env.to_env_action([*pose, 0.9])[9:].tolist() == [0.001, 0.0]
    assert env.to_env_action([*pose, 0.1])[9:].tolist() == [0.09, 0.0]
    tac = VariantActionEnv(None, "tactile-aware")
    assert tac.to_env_action([*pose, 0.03]).tolist() == [*pose, 0.03, 0.0]
    farm = VariantActionEnv(None, "farm")
    assert farm.to_env_action([*pose, 0.03, -2.0]).tolist() == [*pose, 0.03, -2.0]
    with pytest.raises(DataError):
        farm.to_env_action(pose)


@pytest.mark.parametrize("variant", ["farm", "tactile-aware"])
def test_adapter_on_the_simulated_task_environment(variant: str) -> None:
    """The real environment (rendered wrist camera, gel grid or tactile image, ArUco width) through the
    factory farm eval uses gives the dataset's features."""
    from sim.evaluation import make_env_factory

    cfg = ObservationConfig(variant)  # type: ignore[arg-type]
    factory, facts = make_env_factory("grape", cfg.variant, cfg, 0.04)
    adapter = PolicyObservationAdapter(cfg, aruco=facts["aruco"])
    env = factory()
    try:
        obs, _ = env.reset(seed=0)
        out = adapter(obs)
        specs = {k: v for k, v in variant_schema(variant).features.items() if k != ACTION}
        assert {k: v.shape for k, v in out.items()} == {k: s.shape for k, s in specs.items()}
        width = float(out[STATE][specs[STATE].names.index("width")])
        assert adapter.aruco_misses == 0
        assert width == pytest.approx(float(obs["width_m"]), abs=0.003)  # ArUco sees the real finger gap
        assert out[IMAGE].std() > 5  # a rendered scene, not a blank frame
    finally:
        env.close()


def test_feats_force_is_estimated_once_per_frame_for_features_and_measurement() -> None:
    """With FEATS-sourced demonstrations the policy's force features and the rollout's force measurement
    come from one estimate of the same tactile frame."""
    from farm_core.eval.observation import MemoGrid

    calls: list[int] = []

    def estimate(image: np.ndarray) -> np.ndarray:
        calls.append(1)
        grid = np.zeros((3, 24, 32))
        grid[2] = -float(image.mean()) / 255.0 / (24 * 32)  # a darker frame presses less
        return grid

    memo = MemoGrid(estimate)
    adapter = PolicyObservationAdapter(
        ObservationConfig("farm", force_source="feats", width_source="gripper"), feats_grid=memo
    )
    obs = _fake_obs(np.random.default_rng(1))
    state = adapter(obs)[STATE]
    force = memo.force_fn(obs, {})
    assert len(calls) == 1
    assert force == pytest.approx(float(state[0]), abs=1e-6) and force < 0
    adapter(_fake_obs(np.random.default_rng(2), t_ns=1))
    assert len(calls) == 2
    assert memo.force_fn({"image": None}, {}) is None
