"""The force image the policy sees, and pictures of force grids for people.

Force image: the 3x24x32 grid (shear x, shear y, normal z; N per cell) mapped channel by channel to
[0, 1] with FIXED ranges (so the same force always gives the same pixel, across episodes and sensors):

* shear x, shear y: ``(s / shear_range_n + 1) / 2`` clipped to [0, 1] (0.5 = no shear);
* normal z: ``-z / normal_range_n`` clipped to [0, 1] (0 = no contact; FEATS sign, pressing is negative);

then resized to ``size`` x ``size`` (bilinear) and stored as HxWx3 uint8 (``round(255 v)``); the policy
takes it as 3xHxW float in [0, 1] (:func:`force_image_to_float`). The scalar state is the total normal
force (N, negative when pressing).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import numpy.typing as npt

from farm_core.errors import DataError

GridF = npt.NDArray[np.floating]
ImageU8 = npt.NDArray[np.uint8]


@dataclass(frozen=True)
class ForceImageConfig:
    """Fixed per-channel ranges (N per cell) and output size of the force image."""

    shear_range_n: float = 0.05
    normal_range_n: float = 0.3
    size: int = 96

    def __post_init__(self) -> None:
        if self.shear_range_n <= 0 or self.normal_range_n <= 0 or self.size < 1:
            raise DataError(f"force image ranges must be > 0 and size >= 1, got {self}")


def _check_grid(grid_n: GridF) -> np.ndarray:
    g = np.asarray(grid_n, dtype=np.float32)
    if g.ndim != 3 or g.shape[0] != 3:
        raise DataError(f"force grid must be 3xHxW (shear x, shear y, normal z), got shape {g.shape}")
    return g


def normalized_channels(grid_n: GridF, config: ForceImageConfig | None = None) -> npt.NDArray[np.float32]:
    """3xHxW grid (N per cell) -> 3xHxW float32 in [0, 1] by the fixed ranges of ``config``."""
    cfg = config or ForceImageConfig()
    g = _check_grid(grid_n)
    out = np.empty_like(g)
    out[0] = (g[0] / cfg.shear_range_n + 1.0) * 0.5
    out[1] = (g[1] / cfg.shear_range_n + 1.0) * 0.5
    out[2] = -g[2] / cfg.normal_range_n
    return np.clip(out, 0.0, 1.0)


def force_image(grid_n: GridF, config: ForceImageConfig | None = None) -> ImageU8:
    """3x24x32 grid (N per cell) -> ``size`` x ``size`` x 3 uint8 force image (channels shear x, shear y,
    normal z)."""
    cfg = config or ForceImageConfig()
    chans = normalized_channels(grid_n, cfg).transpose(1, 2, 0)
    resized = cv2.resize(np.ascontiguousarray(chans), (cfg.size, cfg.size), interpolation=cv2.INTER_LINEAR)
    return np.clip(np.rint(resized * 255.0), 0, 255).astype(np.uint8)


def force_image_to_float(image_u8: ImageU8) -> npt.NDArray[np.float32]:
    """Stored HxWx3 uint8 force image -> 3xHxW float32 in [0, 1] for the policy."""
    if image_u8.ndim != 3 or image_u8.shape[2] != 3:
        raise DataError(f"force image must be HxWx3, got shape {image_u8.shape}")
    return np.ascontiguousarray(image_u8.transpose(2, 0, 1), dtype=np.float32) / np.float32(255.0)


def total_normal_force_n(grid_n: GridF) -> float:
    """Total normal force (N, negative when pressing): the sum of the normal channel."""
    return float(_check_grid(grid_n)[2].sum(dtype=np.float64))


def force_channels_picture(image_rgb: ImageU8, grid_n: GridF, config: ForceImageConfig | None = None) -> ImageU8:
    """A picture for people: the tactile image, then shear x, shear y, normal z as colour maps of the
    image's size with their totals written on them. Returns HxW*4x3 uint8 RGB."""
    cfg = config or ForceImageConfig()
    h, w = image_rgb.shape[:2]
    chans = normalized_channels(grid_n, cfg)
    g = _check_grid(grid_n)
    names = ("shear x", "shear y", "normal z")
    panels = [np.ascontiguousarray(image_rgb)]
    for c in range(3):
        u8 = np.rint(chans[c] * 255).astype(np.uint8)
        cmap = cv2.COLORMAP_COOL if c < 2 else cv2.COLORMAP_INFERNO
        bgr = cv2.applyColorMap(cv2.resize(u8, (w, h), interpolation=cv2.INTER_NEAREST), cmap)
        label = f"{names[c]} {float(g[c].sum()):+.2f} N"
        cv2.putText(bgr, label, (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA)
        panels.append(np.ascontiguousarray(bgr[..., ::-1]))
    return np.concatenate(panels, axis=1)
