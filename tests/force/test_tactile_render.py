"""Simulated GelSight Mini images: background, normal shading, marker displacement, the cuboid comparison."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from sim.contact import GelContact
from sim.gel_pad import PIXEL_SIZE_M, grid_from_depth
from sim.tactile.dataset import cuboid_press
from sim.tactile.render import GelSightRenderer, RenderConfig, default_renderer, load_nocontact_rgb


def test_no_contact_renders_the_real_background(gelsight_fixtures: Path) -> None:
    real = load_nocontact_rgb(gelsight_fixtures / "nocontact_rgb.png")
    sample = np.load(gelsight_fixtures / "nocontact_train_sensor.npy", allow_pickle=True).item()
    assert np.array_equal(real, sample["gs_img"])  # PNG is BGR on disk, loaded as RGB
    img = GelSightRenderer(config=RenderConfig(noise_std=0.0))(
        GelContact(np.zeros((240, 320), np.float32), np.zeros((3, 24, 32)))
    )
    assert img.shape == (240, 320, 3) and img.dtype == np.uint8
    assert float(np.abs(img.astype(float) - real).mean()) < 3.0  # in-painted gel + marker layer ~ the frame


def test_indentation_shades_only_the_contact() -> None:
    r = GelSightRenderer(config=RenderConfig(noise_std=0.0))
    depth, _ = cuboid_press(normal_force_n=10.0)
    base = r.render(np.zeros_like(depth)).astype(float)
    img = r.render(depth).astype(float)
    diff = np.abs(img - base).sum(axis=2)
    inside = depth > 1e-5
    far = cv2.dilate(inside.astype(np.uint8), np.ones((41, 41), np.uint8)) == 0
    assert diff[inside].mean() > 10 * max(diff[far].mean(), 0.1)
    # opposite edges of the cuboid get different colours (directional RGB lights)
    rows = slice(100, 140)
    cols = np.where(inside[120])[0]
    left, right = (
        img[rows, cols[0] : cols[0] + 4].mean(axis=(0, 1)),
        img[rows, cols[-1] - 3 : cols[-1] + 1].mean(axis=(0, 1)),
    )
    assert np.abs(left - right).max() > 5


def _dot_centroids(img: np.ndarray) -> np.ndarray:
    gray = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY).astype(np.float32)
    mask = (gray < 0.75 * cv2.GaussianBlur(gray, (0, 0), 12)).astype(np.uint8)
    _, _, stats, cents = cv2.connectedComponentsWithStats(mask)
    return cents[1:][stats[1:, 4] > 40]


def test_shear_moves_the_marker_dots() -> None:
    r = GelSightRenderer(config=RenderConfig(noise_std=0.0))
    depth = np.zeros((240, 320), np.float32)
    shift_px = np.array([4.0, -3.0])
    shear = np.broadcast_to((shift_px * PIXEL_SIZE_M).astype(np.float32), (240, 320, 2)).copy()
    a, b = _dot_centroids(r.render(depth)), _dot_centroids(r.render(depth, shear))
    moved = []
    for c in a:
        if 20 < c[0] < 300 and 20 < c[1] < 220:
            d = np.linalg.norm(b - (c + shift_px), axis=1)
            moved.append(d.min())
    assert len(moved) > 30 and np.median(moved) < 1.0


def test_default_renderer_follows_the_protocol() -> None:
    depth, tot = cuboid_press(normal_force_n=5.0)
    contact = GelContact(depth_m=depth, grid_n=grid_from_depth(depth, tot))
    img = default_renderer()(contact)
    assert img.shape == (240, 320, 3) and img.dtype == np.uint8


def test_cuboid_press_looks_like_the_real_frame(gelsight_fixtures: Path, artifacts_dir: Path) -> None:
    real_bgr = cv2.imread(str(gelsight_fixtures / "cuboid_10-2-284.png"))
    real = real_bgr[..., ::-1]
    depth, _ = cuboid_press()
    sim = GelSightRenderer()(GelContact(depth, np.zeros((3, 24, 32))))
    side = np.concatenate([sim, real], axis=1)
    out = artifacts_dir / "tactile_cuboid_sim_vs_real.png"
    cv2.imwrite(str(out), cv2.resize(side[..., ::-1], None, fx=2, fy=2, interpolation=cv2.INTER_NEAREST))
    assert out.is_file()

    # both: the pressed square is lighter than the gel around it, and the overall colour is close
    def lum(img: np.ndarray) -> np.ndarray:
        return cv2.cvtColor(np.ascontiguousarray(img), cv2.COLOR_RGB2GRAY).astype(float)

    inside = (slice(75, 170), slice(100, 200))
    ring = np.ones((240, 320), bool)
    ring[40:205, 60:240] = False
    for img in (sim, real):
        g = lum(img)
        assert g[inside].mean() > g[ring].mean() + 2
    assert np.abs(sim.reshape(-1, 3).mean(0) - real.reshape(-1, 3).mean(0)).max() < 25


def _full_frame_reference(r: GelSightRenderer, depth_m: np.ndarray, shear_m: np.ndarray | None) -> np.ndarray:
    """The image formation computed over the whole frame (no region restriction), noise off."""
    from sim.tactile.render import _shading

    cfg, app = r.config, r.appearance
    d = cv2.GaussianBlur(
        np.clip(depth_m, 0, None).astype(np.float32) / np.float32(PIXEL_SIZE_M), (0, 0), cfg.gel_smoothing_px
    )
    shade, _ = _shading(d, cfg.lights)
    touch = np.clip(d / np.float32(cfg.contact_depth_px), 0, 1)[..., None] * cfg.contact_whitening
    gel = (app.gel_rgb + shade) * (1 - touch) + np.asarray(cfg.contact_tint_rgb, np.float32) * touch
    alpha, dot_rgb = app.dot_alpha, app.dot_rgb
    if shear_m is not None:
        ys, xs = np.mgrid[0:240, 0:320].astype(np.float32)
        s = shear_m.astype(np.float32) / np.float32(PIXEL_SIZE_M)
        mx, my = xs - s[..., 0], ys - s[..., 1]
        alpha = np.asarray(
            cv2.remap(app.dot_alpha, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT), np.float32
        )
        dot_rgb = np.asarray(
            cv2.remap(app.dot_rgb, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT), np.float32
        )
    a = alpha[..., None]
    img = gel * (1 - a) + (dot_rgb + shade * cfg.dot_shading) * a
    return np.asarray(np.clip(img + 0.5, 0, 255).astype(np.uint8))


def test_region_rendering_equals_the_whole_frame_computation() -> None:
    r = GelSightRenderer(config=RenderConfig(noise_std=0.0))
    depth, _ = cuboid_press(normal_force_n=6.0)
    shear = np.zeros((240, 320, 2), np.float32)
    shear[60:120, 80:200] = (0.15e-3, -0.1e-3)
    for d, s in ((depth, None), (depth, shear), (np.zeros_like(depth), shear)):
        got = r.render(d, s).astype(int)
        assert int(np.abs(got - _full_frame_reference(r, d, s).astype(int)).max()) <= 1


def test_sensor_noise_is_fresh_per_frame_with_the_configured_spread() -> None:
    r = GelSightRenderer(config=RenderConfig(noise_std=2.0, seed=3))
    clean = GelSightRenderer(config=RenderConfig(noise_std=0.0)).render(np.zeros((240, 320), np.float32))
    a, b = (r.render(np.zeros((240, 320), np.float32)).astype(float) - clean for _ in range(2))
    assert 1.7 < float(a.std()) < 2.3 and abs(float(a.mean())) < 0.2
    assert float(np.corrcoef(a.ravel(), b.ravel())[0, 1]) < 0.2  # not the same noise twice
