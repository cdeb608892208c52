"""The policy's force image: fixed per-channel ranges, 96x96 uint8 storage, float conversion, total force."""

from __future__ import annotations

import numpy as np
import pytest

from farm_core.errors import DataError
from farm_core.force.force_image import (
    ForceImageConfig,
    force_channels_picture,
    force_image,
    force_image_to_float,
    normalized_channels,
    total_normal_force_n,
)


def test_channels_use_fixed_ranges() -> None:
    cfg = ForceImageConfig(shear_range_n=0.05, normal_range_n=0.3)
    grid = np.zeros((3, 24, 32))
    grid[0, 0, 0] = 0.05  # full positive shear x
    grid[1, 0, 0] = -0.025  # half negative shear y
    grid[2, 0, 0] = -0.15  # half normal range (pressing is negative)
    grid[2, 1, 1] = -1.0  # beyond the range: clipped
    ch = normalized_channels(grid, cfg)
    assert ch[0, 0, 0] == pytest.approx(1.0) and ch[0, 5, 5] == pytest.approx(0.5)
    assert ch[1, 0, 0] == pytest.approx(0.25)
    assert ch[2, 0, 0] == pytest.approx(0.5) and ch[2, 1, 1] == 1.0 and ch[2, 5, 5] == 0.0


def test_force_image_is_96x96_uint8_and_converts_to_float() -> None:
    grid = np.zeros((3, 24, 32))
    grid[2, 8:16, 10:20] = -0.3
    img = force_image(grid)
    assert img.shape == (96, 96, 3) and img.dtype == np.uint8
    assert img[..., 0].min() == img[..., 0].max() == 128  # no shear -> mid grey
    assert img[48, 45, 2] == 255 and img[2, 2, 2] == 0
    f = force_image_to_float(img)
    assert f.shape == (3, 96, 96) and f.dtype == np.float32
    assert f.max() == pytest.approx(1.0) and f[2, 2, 2] == 0.0


def test_total_normal_force_is_grid_sum() -> None:
    grid = np.zeros((3, 24, 32))
    grid[2, :2, :5] = -0.5
    assert total_normal_force_n(grid) == pytest.approx(-5.0)


def test_bad_grid_and_config() -> None:
    with pytest.raises(DataError, match="3xHxW"):
        force_image(np.zeros((24, 32)))
    with pytest.raises(DataError):
        ForceImageConfig(normal_range_n=0.0)


def test_picture_has_input_and_three_channels() -> None:
    pic = force_channels_picture(np.zeros((240, 320, 3), np.uint8), np.zeros((3, 24, 32)))
    assert pic.shape == (240, 1280, 3)
