"""The elastic gel model that turns MuJoCo's contact on the pad into what the GelSight Mini would see.

MuJoCo's rigid contacts give the *totals* (the force on the pad) and, through the gel depth render, the
*shape* of the object in front of the gel (its height above the gel plane). The gel itself is a thin
elastic layer on a rigid backing (Winkler model), the same model the tactile data generator
(``sim.tactile.dataset``) uses, so an estimator trained on that data reads the rig's images correctly:

* normal: the object is pressed into the gel to the depth ``d`` at which
  ``stiffness_n_per_m3 * integral(indentation dA) = |fz|`` (bisection; capped at ``max_depth_m``);
* shear: the gel under the contact is dragged by ``u0 = f_t / (shear_stiffness_n_per_m3 * A_contact)``
  (capped at ``max_shear_disp_m``), with the same drag profile as the generator;
* the ground-truth grid is :func:`sim.gel_pad.grid_from_depth` of that indentation and MuJoCo's totals,
  so its sums equal the contact force exactly.

Keep the defaults equal to ``sim.tactile.dataset.DatasetConfig`` (stiffness, shear stiffness, depth and
shear caps, blur).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import numpy.typing as npt

from sim.contact import GelContact
from sim.gel_pad import IMAGE_COLS, IMAGE_ROWS, PIXEL_SIZE_M, grid_from_depth

F32 = npt.NDArray[np.float32]
F64 = npt.NDArray[np.float64]


@dataclass(frozen=True)
class GelModelConfig:
    """Gel parameters (SI). ``blur_px``: Gaussian smoothing of the indentation (240x320 pixels)."""

    stiffness_n_per_m3: float = 3.0e8
    shear_stiffness_n_per_m3: float = 6.0e7
    max_depth_m: float = 1.6e-3
    max_shear_disp_m: float = 0.7e-3
    blur_px: float = 2.0


def press_depth_m(height_m: F32, force_n: float, stiffness: float, max_depth_m: float, pixel_area_m2: float) -> float:
    """Press depth ``d`` (m) such that ``stiffness * sum(clip(d - height, 0)) * pixel_area = force_n``.

    ``height_m``: object surface height above the gel plane per pixel (negative where MuJoCo's contact
    penetrates). Returns ``max_depth_m`` + min(height) when even that cannot reach the force.
    """
    h = np.asarray(height_m, dtype=np.float64).ravel()
    base = float(h.min())
    if force_n <= 0.0 or not np.isfinite(base):
        return 0.0
    lo, hi = max(base, -max_depth_m), max(base, 0.0) + max_depth_m
    # sum(clip(d - h, 0)) is piecewise linear in d with a knee at each height: with the heights sorted
    # (hs) and their running sums (cs), it is (j + 1) d - cs[j] for hs[j] <= d <= hs[j + 1], so the depth
    # follows exactly from the last knee below the target
    target = force_n / (stiffness * pixel_area_m2)
    hs = np.sort(h)
    cs = np.cumsum(hs)
    knees = np.arange(1, hs.size + 1) * hs - cs  # the sum at d = hs[j]
    j = int(np.searchsorted(knees, target, side="right")) - 1
    d = (target + float(cs[j])) / (j + 1)
    return float(min(max(d, lo), hi))


def gel_contact_from_height(height_m: F32, force_pad_n: npt.ArrayLike, config: GelModelConfig) -> GelContact:
    """GelContact from the object height map above the gel (any multiple of 24x32) and the pad force.

    ``force_pad_n``: (fx, fy, fz) in the sensor frame, fz <= 0 pressing. The returned grid is all zeros
    when the force is zero or nothing lies within reach of the gel; callers then fall back to contact
    points.
    """
    f = np.asarray(force_pad_n, dtype=np.float64).reshape(3)
    h = np.asarray(height_m, dtype=np.float32)
    rows, cols = h.shape
    fz = abs(min(float(f[2]), 0.0))
    zero = GelContact(depth_m=np.zeros((IMAGE_ROWS, IMAGE_COLS), np.float32), grid_n=np.zeros((3, 24, 32), np.float64))
    if fz <= 0.0:
        return zero
    coarse_area = (PIXEL_SIZE_M * IMAGE_ROWS / rows) * (PIXEL_SIZE_M * IMAGE_COLS / cols)
    d = press_depth_m(h, fz, config.stiffness_n_per_m3, config.max_depth_m, coarse_area)
    if d <= float(h.min()):
        return zero
    # upsample the surface, clamping far-away values so interpolation at the silhouette stays local
    h_near = np.minimum(h, np.float32(d + config.max_depth_m))
    h_img = cv2.resize(h_near, (IMAGE_COLS, IMAGE_ROWS), interpolation=cv2.INTER_LINEAR)
    depth = np.clip(np.float32(d) - h_img, 0.0, None).astype(np.float32)
    if config.blur_px > 0:
        depth = cv2.GaussianBlur(depth, (0, 0), config.blur_px, borderType=cv2.BORDER_CONSTANT)
    if not np.any(depth > 0):
        return zero
    grid = grid_from_depth(depth, f)
    shear = _shear_field(depth, f, config)
    return GelContact(depth_m=depth.astype(np.float32), grid_n=grid, shear_m=shear)


def _shear_field(depth: F32, f: F64, config: GelModelConfig) -> F32 | None:
    """Gel displacement (240x320x2, m; x along columns, y along rows) dragged by the tangential force."""
    ft = float(np.hypot(f[0], f[1]))
    if ft <= 0.0:
        return None
    # float32 throughout and OpenCV kernels: this runs on every simulated tactile frame
    mask = depth > np.float32(0.02 * float(depth.max()))
    area = float(np.count_nonzero(mask)) * PIXEL_SIZE_M**2
    if area <= 0.0:
        return None
    contact = mask.astype(np.float32)
    u0 = min(ft / (config.shear_stiffness_n_per_m3 * area), config.max_shear_disp_m)
    ux, uy = u0 * float(f[0]) / ft, u0 * float(f[1]) / ft
    # the wide drag profile (sigma 6 px) is smooth: blur at quarter resolution and upsample (16x cheaper)
    small = cv2.resize(contact, (IMAGE_COLS // 4, IMAGE_ROWS // 4), interpolation=cv2.INTER_AREA)
    drag = cv2.resize(cv2.GaussianBlur(small, (0, 0), 1.5), (IMAGE_COLS, IMAGE_ROWS), interpolation=cv2.INTER_LINEAR)
    drag = np.asarray(drag, np.float32) * np.float32(1.0 / max(float(drag.max()), 1e-6))
    np.clip(drag, 0, 1, out=drag)
    drag = drag * np.float32(0.5) + contact * np.float32(0.5)
    return np.asarray(cv2.merge((drag * np.float32(ux), drag * np.float32(uy))), np.float32)
