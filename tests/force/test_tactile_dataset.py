"""The simulated paired-data generator: force tied to the indentation, grid sums, ranges, determinism."""

from __future__ import annotations

import numpy as np
import pytest

from sim.gel_pad import PIXEL_SIZE_M
from sim.tactile.dataset import SHAPES, DatasetConfig, TactileDataGenerator, indenter_height, pixel_coords_m


def test_samples_tie_force_to_indentation() -> None:
    cfg = DatasetConfig()
    gen = TactileDataGenerator(cfg, seed=3)
    shapes = set()
    for _ in range(24):
        s = gen.sample()
        shapes.add(s.shape)
        assert s.image.shape == (240, 320, 3) and s.image.dtype == np.uint8
        assert s.grid_n.shape == (3, 24, 32)
        assert np.allclose(s.grid_n.reshape(3, -1).sum(axis=1), s.total_n, atol=1e-9)
        fz = s.total_n[2]
        assert -cfg.max_normal_force_n - 1e-6 <= fz <= 0.0
        volume = float(s.depth_m.sum(dtype=np.float64)) * PIXEL_SIZE_M**2
        if s.shape == "none":
            assert fz == 0.0 and volume == 0.0
            continue
        k = -fz / volume
        assert abs(k / cfg.stiffness_n_per_m3 - 1) <= cfg.stiffness_spread + 1e-6
        assert float(s.depth_m.max()) <= cfg.max_depth_m
        ft = float(np.hypot(s.total_n[0], s.total_n[1]))
        assert ft <= cfg.max_friction * abs(fz) + 1e-9
        if s.shear_m is None:
            assert ft == 0.0
    assert len(shapes) >= 4


def test_generator_is_deterministic() -> None:
    a, b = TactileDataGenerator(seed=5).sample(), TactileDataGenerator(seed=5).sample()
    assert np.array_equal(a.image, b.image) and np.array_equal(a.grid_n, b.grid_n)


@pytest.mark.parametrize("shape", SHAPES)
def test_indenter_heights_have_their_lowest_point_at_zero(shape: str) -> None:
    x, y = pixel_coords_m()
    from sim.tactile.dataset import sample_shape_params

    p = sample_shape_params(shape, np.random.default_rng(0), 0.0)
    h = indenter_height(shape, x, y, p, (0.0, 0.0), 0.3)
    assert h.shape == (240, 320) and float(h.min()) == 0.0 and float(h[120, 160]) < 1e-3
