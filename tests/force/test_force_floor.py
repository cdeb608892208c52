"""The normal-force error floor of the simulated tactile data: what the frame does not show."""

from __future__ import annotations

from dataclasses import replace

import cv2
import numpy as np
import pytest

from farm_core.force.estimator import SIM_WEIGHTS, ForceEstimator
from sim.gel_pad import PIXEL_SIZE_M
from sim.tactile.dataset import LIGHT_GAIN_RANGE, DatasetConfig, indenter_height, pixel_coords_m
from sim.tactile.force_floor import fz_mae_floor_n, relative_floor, unseen_force_scales
from sim.tactile.render import GelSightRenderer, RenderConfig, default_appearance


def _sphere_press(radius_m: float, footprint_m: float, light_gain: float) -> tuple[np.ndarray, float]:
    """A centred sphere pressed until its footprint has radius ``footprint_m``, rendered noise-free with the
    shipped lights times ``light_gain``; returns the frame and its normal force (N, negative)."""
    cfg = DatasetConfig()
    x, y = pixel_coords_m()
    height = indenter_height("sphere", x, y, {"radius": radius_m}, (0.0, 0.0), 0.0)
    depth = np.clip(np.float32(footprint_m**2 / (2 * radius_m)) - height, 0, None).astype(np.float32)
    depth = cv2.GaussianBlur(depth, (0, 0), cfg.gel_blur_px, borderType=cv2.BORDER_CONSTANT)
    fz = -cfg.stiffness_n_per_m3 * float(depth.sum(dtype=np.float64)) * PIXEL_SIZE_M**2
    base = RenderConfig(noise_std=0.0)
    lights = tuple(
        replace(lt, rgb=(lt.rgb[0] * light_gain, lt.rgb[1] * light_gain, lt.rgb[2] * light_gain)) for lt in base.lights
    )
    return GelSightRenderer(default_appearance(), replace(base, lights=lights)).render(depth), fz


@pytest.fixture(scope="module")
def estimator() -> ForceEstimator:
    return ForceEstimator.load(SIM_WEIGHTS)


@pytest.mark.parametrize("gain", LIGHT_GAIN_RANGE)
def test_the_light_gain_does_not_show_in_the_frame(gain: float, estimator: ForceEstimator) -> None:
    """A sphere under brighter lights renders the frame of a flatter sphere pressed deeper, to within a
    grey level, while the forces differ by the gain: no estimator can tell them apart."""
    radius, footprint = 8e-3, 3e-3
    lit, fz_lit = _sphere_press(radius, footprint, gain)
    other, fz_other = _sphere_press(radius / gain, footprint, 1.0)
    assert np.abs(lit.astype(int) - other.astype(int)).max() <= 1
    assert fz_other / fz_lit == pytest.approx(gain, rel=0.01)
    a, b = estimator.estimate_batch([lit, other])
    assert a.fz_n == pytest.approx(b.fz_n, rel=0.03)


def test_without_unseen_draws_there_is_no_floor() -> None:
    plain = DatasetConfig(stiffness_spread=0.0, randomize_appearance=False)
    assert np.all(unseen_force_scales(plain, 1000) == 1.0)
    assert relative_floor(plain) == 0.0
    assert fz_mae_floor_n([-5.0, -10.0], plain) == 0.0


def test_the_floor_follows_the_generator_spreads() -> None:
    """The stiffness alone (s = 1/k, k uniform in 1 +- a) costs E|1/k - 1| ~ a/2; the randomised lights add
    about a quarter of their range on the randomised share."""
    spread = 0.03
    stiffness_only = DatasetConfig(stiffness_spread=spread, randomize_appearance=False)
    assert relative_floor(stiffness_only) == pytest.approx(spread / 2, rel=0.03)
    default = DatasetConfig()
    frac = relative_floor(default)
    lights = (LIGHT_GAIN_RANGE[1] - LIGHT_GAIN_RANGE[0]) / 4 * (1 - default.nominal_fraction)
    assert lights < frac < lights + spread / 2
    assert fz_mae_floor_n([-8.0, 0.0, 8.0], default) == pytest.approx(16.0 / 3 * frac)
    with pytest.raises(ValueError, match="at least one sample"):
        fz_mae_floor_n([], default)
