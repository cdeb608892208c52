"""FEATS preprocessing and output normalisation (with the real FEATS normalisation file)."""

from __future__ import annotations

import json
import pickle
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from farm_core.errors import DataError
from farm_core.force.normalization import ForceNormalization, load_normalization
from farm_core.force.preprocess import check_crop, feats_crop, half_resolution_blur, to_input_tensor


def test_feats_crop_geometry() -> None:
    # a raw frame already at 895x672 whose pixels encode their own row/column
    rows, cols = np.mgrid[0:672, 0:895]
    raw = np.stack([rows % 256, cols % 256, (cols // 256) * 60], axis=-1).astype(np.uint8)
    crop = feats_crop(raw)
    assert crop.shape == (240, 320, 3) and crop.dtype == np.uint8
    # 96 rows and 127 columns cropped from each side, last column dropped -> 480x640 from (96, 127)
    expected = cv2.resize(raw[96 : 672 - 96, 127 : 895 - 127][:, :-1], (320, 240))
    assert np.array_equal(crop, expected)
    assert raw[96 : 672 - 96, 127 : 895 - 127][:, :-1].shape == (480, 640, 3)


def test_feats_crop_converts_bgr() -> None:
    raw = np.zeros((480, 640, 3), np.uint8)
    raw[..., 0] = 200  # blue in BGR
    assert feats_crop(raw, bgr=True)[..., 2].min() == 200


def test_wrong_size_frame_says_what_is_expected() -> None:
    with pytest.raises(DataError, match=r"expected 240x320x3 uint8 RGB"):
        check_crop(np.zeros((480, 640, 3), np.uint8))
    with pytest.raises(DataError, match="expected a 240x320x3"):
        to_input_tensor(np.zeros((240, 320), np.uint8))


def test_input_tensor_is_rgb_over_255() -> None:
    f = np.zeros((240, 320, 3), np.uint8)
    f[..., 1] = 255
    t = to_input_tensor(f, channels_last=True)
    assert t.shape == (1, 3, 240, 320)
    assert float(t[0, 1].min()) == 1.0 and float(t[0, 0].max()) == 0.0
    assert t.is_contiguous(memory_format=torch.channels_last)


def test_feats_normalisation_file_loads(gelsight_fixtures: Path) -> None:
    norm = load_normalization(gelsight_fixtures / "normalization_08042025_122519.npy")
    raw = np.load(gelsight_fixtures / "normalization_08042025_122519.npy", allow_pickle=True).item()
    assert norm.grid_min[2] == pytest.approx(raw["grid_z"]["min"]) == pytest.approx(-0.8630226, abs=1e-6)
    assert norm.grid_max[0] == pytest.approx(raw["grid_x"]["max"])
    # FEATS un-normalisation: shear from [-1, 1], normal from [0, 1]
    out = np.zeros((3, 24, 32))
    out[0], out[1], out[2] = -1.0, 1.0, 0.0
    g = norm.unnormalize(out)
    assert g[0, 0, 0] == pytest.approx(raw["grid_x"]["min"])
    assert g[1, 0, 0] == pytest.approx(raw["grid_y"]["max"])
    assert g[2, 0, 0] == pytest.approx(raw["grid_z"]["min"])
    assert norm.unnormalize(np.ones((3, 1, 1)))[2, 0, 0] == pytest.approx(raw["grid_z"]["max"])
    grid = np.random.default_rng(0).normal(0, 0.1, (3, 24, 32))
    assert np.allclose(norm.unnormalize(norm.normalize(grid)), grid)
    tg = torch.from_numpy(grid)
    assert torch.allclose(norm.unnormalize(norm.normalize(tg)), tg)


def test_feats_sample_grid_is_zero(gelsight_fixtures: Path) -> None:
    sample = np.load(gelsight_fixtures / "nocontact_train_sensor.npy", allow_pickle=True).item()
    assert sample["gs_img"].shape == (240, 320, 3)
    assert float(np.abs(sample["grid_z"]).max()) == 0.0


def test_normalisation_missing_keys_fail(tmp_path: Path) -> None:
    bad = tmp_path / "norm.npy"
    np.save(bad, np.array({"grid_x": {"min": -1, "max": 1}, "grid_y": {"min": -1, "max": 1}}, dtype=object))
    with pytest.raises(DataError, match=r"lacks grid_z.*expected keys grid_x, grid_y, grid_z"):
        load_normalization(bad)
    js = tmp_path / "n.json"
    js.write_text(json.dumps({"grid_x": {"min": 0}, "grid_y": {}, "grid_z": {}}))
    with pytest.raises(DataError, match="'min' and 'max'"):
        load_normalization(js)
    with pytest.raises(DataError, match="does not exist"):
        load_normalization(tmp_path / "missing.npy")
    pk = tmp_path / "list.npy"
    with open(pk, "wb") as fh:
        pickle.dump([1, 2], fh)
    with pytest.raises(DataError):
        load_normalization(pk)


def test_json_round_trip(tmp_path: Path) -> None:
    norm = ForceNormalization((-0.1, -0.2, -0.5), (0.1, 0.2, 0.0))
    norm.save_json(tmp_path / "n.json")
    back = load_normalization(tmp_path / "n.json")
    assert back.grid_min == norm.grid_min and back.grid_max == norm.grid_max
    with pytest.raises(DataError, match="min < max"):
        ForceNormalization((0.0, 0.0, 0.0), (0.0, 1.0, 1.0))


def test_contact_highpass_flattens_the_gel_and_keeps_contact(gelsight_fixtures: Path) -> None:
    from farm_core.force.preprocess import ContactHighPass
    from sim.tactile.dataset import cuboid_press
    from sim.tactile.render import GelSightRenderer

    hp = ContactHighPass()
    none = cv2.imread(str(gelsight_fixtures / "nocontact_rgb.png"))[..., ::-1].copy()
    flat = hp(none).astype(float)
    assert flat.shape == (240, 320, 3) and abs(flat.mean() - 128) < 3 and flat.std() < 12
    depth, _ = cuboid_press(normal_force_n=10.0)
    pressed = hp(GelSightRenderer()(__import__("sim.contact").contact.GelContact(depth, np.zeros((3, 24, 32)))))
    d = np.abs(pressed.astype(float) - 128).mean(axis=2)
    edge = (depth > 1e-6) & (cv2.dilate((depth > 1e-6).astype(np.uint8), np.ones((5, 5))) > 0)
    assert d[edge].mean() > d[depth <= 0].mean()


def _highpass_reference(hp: object, frame: np.ndarray) -> np.ndarray:
    """The contact high-pass written plainly in numpy (the formula of ContactHighPass's docstring)."""
    blur = half_resolution_blur
    f = frame.astype(np.float32)
    gray = f.mean(axis=2)
    dots = cv2.dilate((gray < hp.dot_ratio * blur(gray, 24.0)).astype(np.uint8), hp._kernel)  # type: ignore[attr-defined]
    keep = (1.0 - dots.astype(np.float32))[..., None]
    filled = blur(f * keep, 6.0) / np.maximum(blur(np.repeat(keep, 3, axis=2), 6.0), 1e-3)
    gel = np.where(keep > 0, f, filled)
    out = 128.0 + hp.gain * (gel - blur(gel, hp.sigma_px)) + 0.5  # type: ignore[attr-defined]
    return np.clip(out, 0, 255).astype(np.uint8)


def test_contact_highpass_equals_the_plain_formula(gelsight_fixtures: Path) -> None:
    from farm_core.force.preprocess import ContactHighPass

    hp = ContactHighPass()
    rng = np.random.default_rng(3)
    for name in ("nocontact_rgb.png", "cuboid_10-2-284.png"):
        frame = cv2.imread(str(gelsight_fixtures / name))[..., ::-1].copy()
        noisy = np.clip(frame.astype(int) + rng.integers(-25, 26, frame.shape), 0, 255).astype(np.uint8)
        for img in (frame, noisy):
            diff = np.abs(hp(img).astype(int) - _highpass_reference(hp, img))
            assert diff.max() <= 1 and (diff > 0).mean() < 1e-3


def test_contact_highpass_position_code_marks_where_on_the_pad(gelsight_fixtures: Path) -> None:
    """The ramps tell the (translation-equivariant) network where it is: red grows left to right, green
    top to bottom, by twice the code; blue, and everything with the code off, stays as before."""
    from farm_core.force.preprocess import ContactHighPass

    frame = cv2.imread(str(gelsight_fixtures / "nocontact_rgb.png"))[..., ::-1].copy()
    plain, coded = ContactHighPass()(frame).astype(float), ContactHighPass(position_code=40.0)(frame).astype(float)
    assert abs((coded[:, -8:, 0].mean() - coded[:, :8, 0].mean()) - 80.0) < 8.0
    assert abs((coded[-8:, :, 1].mean() - coded[:8, :, 1].mean()) - 80.0) < 8.0
    assert np.array_equal(coded[..., 2], plain[..., 2])
    assert ContactHighPass(position_code=40.0).to_dict()["position_code"] == 40.0


def test_head_geometry_matches_the_network() -> None:
    """The head map's size and the pixels the nearest resize reads, as the cell-aligned stage assumes."""
    from farm_core.force.network import FeatsUNet, head_map_size, sampled_head_indices

    model = FeatsUNet().eval()
    with torch.no_grad():
        feats = model.encoder(torch.rand(1, 3, 240, 320))
        head = model.head(model.decoder(feats[-1], feats[-2::-1]))
        out = model(torch.rand(1, 3, 240, 320))
    assert tuple(head.shape[-2:]) == head_map_size() == (52, 132)
    marks = torch.arange(52 * 132, dtype=torch.float32).reshape(1, 1, 52, 132)
    picked = torch.nn.functional.interpolate(marks, out.shape[-2:])[0, 0]
    rows, cols = sampled_head_indices(52, 24), sampled_head_indices(132, 32)
    assert torch.equal(picked, marks[0, 0][rows][:, cols])


def test_cell_aligned_stage_puts_each_cell_where_its_output_is_read(gelsight_fixtures: Path) -> None:
    """A small press centred on pad cell (i, j) shows up at the input pixel above head pixel
    (floor(i*52/24), floor(j*132/32)); no contact leaves the input mid-grey; outside the head's centre
    region the input is exactly mid-grey."""
    from farm_core.force.network import sampled_head_indices
    from farm_core.force.preprocess import CellAlignedHighPass
    from sim.contact import GelContact
    from sim.tactile.render import GelSightRenderer, RenderConfig

    stage = CellAlignedHighPass()
    none = cv2.imread(str(gelsight_fixtures / "nocontact_rgb.png"))[..., ::-1].copy()
    assert np.percentile(np.abs(stage(none).astype(int) - 128), 99) <= 12
    renderer = GelSightRenderer(config=RenderConfig(noise_std=0.0))
    flat = stage(renderer(GelContact(np.zeros((240, 320), np.float32), np.zeros((3, 24, 32))))).astype(int) - 128
    rows, cols = sampled_head_indices(52, 24), sampled_head_indices(132, 32)
    ys, xs = np.mgrid[0:240, 0:320]
    for i, j in ((3, 4), (12, 16), (20, 27)):
        cy, cx = 10 * i + 4.5, 10 * j + 4.5
        r2 = (ys - cy) ** 2 + (xs - cx) ** 2
        depth = np.where(r2 < 8**2, 12 * 0.07e-3 * (1 - r2 / 8**2), 0.0).astype(np.float32)  # a 0.84 mm dome
        img = stage(renderer(GelContact(depth, np.zeros((3, 24, 32))))).astype(int) - 128
        assert np.array_equal(img[: stage.top], np.zeros_like(img[: stage.top]))
        assert np.array_equal(img[:, : stage.left], np.zeros_like(img[:, : stage.left]))
        change = np.abs(img - flat).sum(axis=2).astype(float)
        weights = change / change.sum()
        mean_row, mean_col = (weights * ys).sum() - stage.top, (weights * xs).sum() - stage.left
        assert abs(mean_row - rows[i]) <= 1.0 and abs(mean_col - cols[j]) <= 1.0, (i, j, mean_row, mean_col)


def test_cell_aligned_stage_equals_the_plain_formula(gelsight_fixtures: Path) -> None:
    """mid-grey + gain * (anti-aliased high-pass sampled at the cell-aligned positions), rounded, in the
    head's centre; mid-grey elsewhere: bit for bit, on real frames and a noisy one."""
    from farm_core.force.preprocess import CELL_ALIGNED_BACKGROUND_U8, CellAlignedHighPass

    stage = CellAlignedHighPass()
    rng = np.random.default_rng(4)
    for name in ("nocontact_rgb.png", "cuboid_10-2-284.png"):
        frame = cv2.imread(str(gelsight_fixtures / name))[..., ::-1].copy()
        noisy = np.clip(frame.astype(int) + rng.integers(-25, 26, frame.shape), 0, 255).astype(np.uint8)
        for img in (frame, noisy):
            smooth = cv2.GaussianBlur(stage.highpass.signal(img), (0, 0), sigmaX=stage._sigma_x, sigmaY=stage._sigma_y)
            sampled = cv2.remap(smooth, stage._map_x, stage._map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
            expected = np.full((240, 320, 3), CELL_ALIGNED_BACKGROUND_U8, np.uint8)
            r = stage.content_region
            value = np.float32(CELL_ALIGNED_BACKGROUND_U8 + 0.5) + np.float32(stage.gain) * sampled
            expected[r.r0 : r.r1, r.c0 : r.c1] = np.floor(np.clip(value, 0, 255)).astype(np.uint8)
            assert np.array_equal(stage(img), expected)


def test_cell_aligned_stage_round_trips_through_a_checkpoint(tmp_path: Path) -> None:
    from farm_core.force.estimator import load_input_transform, save_checkpoint
    from farm_core.force.network import FeatsUNet
    from farm_core.force.preprocess import CellAlignedHighPass

    stage = CellAlignedHighPass(gain=1.5)
    norm = ForceNormalization((-0.1, -0.1, -0.3), (0.1, 0.1, 0.0))
    path = save_checkpoint(FeatsUNet(), norm, tmp_path / "w.safetensors", input_transform=stage)
    back = load_input_transform(path)
    assert isinstance(back, CellAlignedHighPass) and back.to_dict() == stage.to_dict()
    cfg = json.loads(path.with_suffix(".json").read_text())
    cfg["input_transform"]["cell_aligned_highpass"]["sharpness"] = 3
    path.with_suffix(".json").write_text(json.dumps(cfg))
    with pytest.raises(DataError, match="unknown parameters"):
        load_input_transform(path)


def test_grey_levels_are_computed_once_for_the_stage_and_the_dots(gelsight_fixtures: Path) -> None:
    """The estimator hands one frame's grey levels to both the input stage and the marker detection: the
    same results as each computing them, and the levels cannot be changed by either."""
    from farm_core.force.marker_shear import detect_markers
    from farm_core.force.preprocess import CellAlignedHighPass, grey_levels

    stage = CellAlignedHighPass()
    for name in ("nocontact_rgb.png", "cuboid_10-2-284.png"):
        frame = cv2.imread(str(gelsight_fixtures / name))[..., ::-1].copy()
        levels = grey_levels(frame)
        assert not levels.gray.flags.writeable and not levels.brightness.flags.writeable
        assert np.array_equal(stage(frame, levels), stage(frame))
        assert np.array_equal(detect_markers(frame, levels=levels), detect_markers(frame))
