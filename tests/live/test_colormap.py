"""Force grids as colour images: shape, the fixed ranges, the FEATS sign of the normal channel."""

from __future__ import annotations

import cv2
import numpy as np

from app.live.colormap import ForceDisplayRanges, colorize_channel, colorize_grid


def _turbo(u8: int) -> np.ndarray:
    bgr = cv2.applyColorMap(np.array([[u8]], np.uint8), cv2.COLORMAP_TURBO)[0, 0]
    return bgr[::-1]


def test_grid_becomes_three_upscaled_rgb_images() -> None:
    r = ForceDisplayRanges(shear_abs_n=0.05, normal_min_n=-0.3, upscale=4)
    grid = np.zeros((3, 24, 32))
    images = colorize_grid(grid, r)
    assert len(images) == 3
    for img in images:
        assert img.shape == (96, 128, 3) and img.dtype == np.uint8 and img.flags.c_contiguous
    # zero shear sits in the middle of the symmetric range, zero normal force at the cold end
    assert np.array_equal(images[0][0, 0], _turbo(127))
    assert np.array_equal(images[2][0, 0], _turbo(0))


def test_pressing_is_hot_and_values_are_clipped_to_the_range() -> None:
    r = ForceDisplayRanges(shear_abs_n=0.05, normal_min_n=-0.3, upscale=2)
    grid = np.zeros((3, 24, 32))
    grid[2, 10, 20] = -0.3  # FEATS sign: pressing is negative
    grid[2, 0, 0] = -5.0  # beyond the range: clipped to the hot end
    grid[0, 5, 5] = 1.0  # shear beyond +range
    grid[0, 6, 6] = -1.0
    sx, _sy, nz = colorize_grid(grid, r)
    assert np.array_equal(nz[2 * 10, 2 * 20], _turbo(255))
    assert np.array_equal(nz[0, 0], _turbo(255))
    assert np.array_equal(nz[2 * 10 + 1, 2 * 20 + 1], _turbo(255))  # nearest upscale keeps cells sharp
    assert np.array_equal(sx[2 * 5, 2 * 5], _turbo(255))
    assert np.array_equal(sx[2 * 6, 2 * 6], _turbo(0))


def test_channel_maps_linearly_between_lo_and_hi() -> None:
    ch = np.array([[0.0, 0.5, 1.0]])
    img = colorize_channel(ch, 0.0, 1.0, 1)
    assert np.array_equal(img[0, 0], _turbo(0))
    assert np.array_equal(img[0, 1], _turbo(127))
    assert np.array_equal(img[0, 2], _turbo(255))


def test_every_level_is_opencvs_turbo() -> None:
    """The colour table is OpenCV's turbo map, level for level (read once instead of per image)."""
    levels = np.arange(256, dtype=np.float64).reshape(16, 16) / 255.0
    img = colorize_channel(levels, 0.0, 1.0, 1)
    u8 = (np.clip(levels, 0, 1) * 255.0).astype(np.uint8)
    assert np.array_equal(img, cv2.applyColorMap(u8, cv2.COLORMAP_TURBO)[..., ::-1])
