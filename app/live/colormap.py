"""Force grids as colour images for people: each channel colour-mapped over a fixed, documented range."""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np
import numpy.typing as npt


@dataclass(frozen=True)
class ForceDisplayRanges:
    """Display ranges in N per cell: shear channels symmetric around 0, normal from ``normal_min_n`` to 0."""

    shear_abs_n: float = 0.05
    normal_min_n: float = -0.3
    upscale: int = 6


@lru_cache(maxsize=1)
def _turbo_rgb() -> npt.NDArray[np.uint8]:
    """OpenCV's turbo colour map as a 256x3 RGB table (``applyColorMap`` rebuilds it on every call, and
    the live view colours three grids per tactile frame)."""
    bgr = cv2.applyColorMap(np.arange(256, dtype=np.uint8).reshape(256, 1), cv2.COLORMAP_TURBO)
    table: npt.NDArray[np.uint8] = np.ascontiguousarray(bgr.reshape(256, 3)[:, ::-1], dtype=np.uint8)
    table.setflags(write=False)
    return table


def colorize_channel(channel: npt.NDArray[np.floating], lo: float, hi: float, upscale: int) -> npt.NDArray[np.uint8]:
    """A 24x32 channel as an (24*upscale)x(32*upscale)x3 uint8 RGB image (turbo colour map, lo..hi)."""
    scaled = np.clip((np.asarray(channel, dtype=np.float64) - lo) / (hi - lo), 0.0, 1.0)
    u8 = (scaled * 255.0).astype(np.uint8)
    rgb = _turbo_rgb()[u8]
    return np.asarray(
        cv2.resize(rgb, (u8.shape[1] * upscale, u8.shape[0] * upscale), interpolation=cv2.INTER_NEAREST),
        dtype=np.uint8,
    )


def colorize_grid(
    grid_n: npt.NDArray[np.floating], ranges: ForceDisplayRanges | None = None
) -> tuple[npt.NDArray[np.uint8], npt.NDArray[np.uint8], npt.NDArray[np.uint8]]:
    """The three channels (shear x, shear y, normal z) of a 3x24x32 grid as colour images.

    Normal force is negative when pressing, so it is drawn with -normal: hot where the gel is pressed.
    """
    r = ranges or ForceDisplayRanges()
    sx = colorize_channel(grid_n[0], -r.shear_abs_n, r.shear_abs_n, r.upscale)
    sy = colorize_channel(grid_n[1], -r.shear_abs_n, r.shear_abs_n, r.upscale)
    nz = colorize_channel(-np.asarray(grid_n[2]), 0.0, -r.normal_min_n, r.upscale)
    return sx, sy, nz
