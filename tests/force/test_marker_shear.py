"""Shear from marker-dot motion: dot detection, registration of the sensor's pattern, the shear totals, and
`farm force calibrate-shear`."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from app.cli.main import main
from farm_core.errors import DataError
from farm_core.force.estimator import SIM_WEIGHTS, ForceEstimator
from farm_core.force.marker_shear import MarkerShear, detect_markers, drag_profile, fit_gain, register_markers
from farm_core.force.network import FeatsUNet
from farm_core.force.normalization import ForceNormalization
from sim.gel_pad import PIXEL_SIZE_M
from sim.tactile.dataset import cuboid_press, randomized_appearance
from sim.tactile.render import GelSightRenderer, RenderConfig, default_appearance, load_nocontact_rgb


@pytest.fixture(scope="module")
def reference() -> np.ndarray:
    return detect_markers(load_nocontact_rgb())


def test_the_gelsight_minis_dots_are_found(reference: np.ndarray) -> None:
    alpha = default_appearance().dot_alpha
    assert len(reference) == 63  # 7 x 9
    xi, yi = np.round(reference).astype(int).T
    assert float(alpha[yi, xi].min()) > 0.5  # every centre lies on a dot
    with pytest.raises(DataError, match="240x320x3 uint8"):
        detect_markers(np.zeros((480, 640, 3), np.uint8))


def test_another_mounting_registers_with_still_dots(reference: np.ndarray) -> None:
    """A shifted, rotated, rescaled look of the sensor (the data generator's): the registered reference
    dots sit on the detected ones to a fraction of a pixel."""
    for seed in range(4):
        look = randomized_appearance(default_appearance(), np.random.default_rng(seed))
        frame = GelSightRenderer(look, RenderConfig(noise_std=1.0)).render(np.zeros((240, 320), np.float32))
        points = detect_markers(frame)
        reg = register_markers(points, reference)
        assert reg.matched.sum() >= 45
        assert float(np.median(np.linalg.norm(reg.offset_px[reg.matched], axis=1))) < 0.3
        # the next frame starts from this map (the sensor stays on its mount) and lands on the same one
        again = register_markers(points, reference, initial=reg.affine)
        np.testing.assert_allclose(again.affine, reg.affine, atol=1e-6)
        # a start one pitch off is refused by its check and the search finds the map anyway
        wrong = reg.affine + np.array([[0.0, 0.0, 33.0], [0.0, 0.0, 0.0]])
        recovered = register_markers(points, reference, initial=wrong)
        np.testing.assert_allclose(recovered.affine, reg.affine, atol=1e-3)


def test_dragged_dots_move_by_the_gel_displacement(reference: np.ndarray) -> None:
    shear = np.zeros((240, 320, 2), np.float32)
    shear[70:170, 100:220] = (3.0 * PIXEL_SIZE_M, -2.0 * PIXEL_SIZE_M)  # 3 px right, 2 px up
    frame = GelSightRenderer(config=RenderConfig(noise_std=1.0)).render(np.zeros((240, 320), np.float32), shear)
    points = detect_markers(frame)
    reg = register_markers(points, reference)
    inside = reg.matched & (points[:, 0] > 110) & (points[:, 0] < 210) & (points[:, 1] > 80) & (points[:, 1] < 160)
    outside = reg.matched & ((points[:, 0] < 80) | (points[:, 0] > 240) | (points[:, 1] < 50) | (points[:, 1] > 190))
    assert inside.sum() >= 6 and outside.sum() >= 20
    np.testing.assert_allclose(reg.offset_px[inside].mean(axis=0), (3.0, -2.0), atol=0.3)
    assert float(np.abs(reg.offset_px[outside]).max()) < 0.5


def test_shear_follows_the_drag_and_needs_a_press(reference: np.ndarray) -> None:
    """A press dragged by the gel model's profile: the fitted displacement times the contact area."""
    depth, _ = cuboid_press(normal_force_n=8.0)
    normal = np.zeros((24, 32))
    rows, cols = np.nonzero(depth[5::10, 5::10] > 0)
    normal[rows, cols] = -8.0 / len(rows)
    drag, area_px = drag_profile(normal)
    u = (2.0, -1.0)  # px
    shear = np.stack([drag * u[0] * PIXEL_SIZE_M, drag * u[1] * PIXEL_SIZE_M], axis=-1).astype(np.float32)
    frame = GelSightRenderer(config=RenderConfig(noise_std=1.0)).render(depth, shear)
    ms = MarkerShear(reference, gain_n_per_px3=1e-5)
    fx, fy = ms.totals(frame, normal)
    np.testing.assert_allclose((fx, fy), 1e-5 * area_px * np.array(u), rtol=0.25)
    grids = ms.grids(frame, normal)
    assert grids.shape == (2, 24, 32)
    np.testing.assert_allclose(grids.sum(axis=(1, 2)), (fx, fy), rtol=1e-5)
    assert not np.any(grids[:, normal == 0])  # spread only where the gel is pressed
    assert not np.any(ms.totals(frame, np.zeros((24, 32))))  # nothing presses: nothing drags


def test_gain_fit_and_config_round_trip(reference: np.ndarray) -> None:
    rng = np.random.default_rng(0)
    feats = rng.normal(size=(50, 2)) * 1e4
    assert fit_gain(feats, 2.5e-5 * feats) == pytest.approx(2.5e-5)
    with pytest.raises(DataError, match="no marker motion"):
        fit_gain(np.zeros((3, 2)), np.ones((3, 2)))
    ms = MarkerShear(reference, 2.5e-5)
    back = MarkerShear.from_dict(ms.to_dict())
    np.testing.assert_allclose(back.reference_px, reference, atol=1e-3)
    assert back.gain_n_per_px3 == ms.gain_n_per_px3
    with pytest.raises(DataError, match="gain_n_per_px3"):
        MarkerShear.from_dict({"reference_px": reference.tolist()})
    with pytest.raises(DataError, match="at least"):
        MarkerShear(reference[:3], 1.0)


def test_the_shipped_estimator_reads_shear_from_the_dots() -> None:
    est = ForceEstimator.load(SIM_WEIGHTS)
    assert est.shear is not None and len(est.shear.reference_px) == 63
    est.set_marker_reference(load_nocontact_rgb())
    norm = ForceNormalization.from_mapping(
        {k: {"min": -1.0, "max": 1.0} for k in ("grid_x", "grid_y", "grid_z")}, "test"
    )
    plain = ForceEstimator(FeatsUNet(), norm)
    with pytest.raises(DataError, match="no reference to set"):
        plain.set_marker_reference(load_nocontact_rgb())


def test_calibrate_shear_writes_the_gain(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    weights = tmp_path / "sim_feats.safetensors"
    shutil.copy(SIM_WEIGHTS, weights)
    cfg = json.loads(SIM_WEIGHTS.with_suffix(".json").read_text())
    del cfg["marker_shear"]
    weights.with_suffix(".json").write_text(json.dumps(cfg))
    assert ForceEstimator.load(weights).shear is None
    rc = main(
        ["force", "calibrate-shear", "--weights", str(weights), "--samples", "24", "--eval-samples", "8", "--json"]
    )
    assert rc == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert out["reference_dots"] == 63 and 0 < out["gain_n_per_px3"] < 1e-3
    written = json.loads(weights.with_suffix(".json").read_text())
    assert written["marker_shear"]["fit"] == {"samples": 24, "seed": 999, "generator": "sim.tactile.dataset"}
    assert written["heldout"]["samples"] == 8 and "fp32_fz_mae_n" in written["heldout"]
    assert ForceEstimator.load(weights).shear is not None
    assert main(["force", "calibrate-shear", "--weights", str(tmp_path / "missing.pt")]) == 2
    assert "JSON config" in capsys.readouterr().err


def test_a_press_over_most_of_the_pad_reads_no_shear(gelsight_fixtures: Path) -> None:
    """The real cuboid press leaves too few still dots to register the pattern by: shear is not observable,
    so it reads zero rather than the patterns' misfit; its normal force still reads."""
    frame = np.ascontiguousarray(cv2.imread(str(gelsight_fixtures / "cuboid_10-2-284.png"))[..., ::-1])
    est = ForceEstimator.load(SIM_WEIGHTS)
    e = est.estimate(frame)
    assert e.fz_n < -3.0 and e.fx_n == 0.0 and e.fy_n == 0.0
