"""Geometry of the GelSight Mini gel pad and the conversion from gel indentation to a force grid.

The tactile image (240x320) and the FEATS force grid (24x32) cover the same field of view of the gel:
one grid cell is ``CELL_SIZE_M`` square and spans 10x10 image pixels. Both the simulated rig (ground
truth) and the sim-trained estimator's data generator use :func:`grid_from_depth`, so the estimator
learns exactly the distribution the rig reports.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

GRID_ROWS = 24
GRID_COLS = 32
IMAGE_ROWS = 240
IMAGE_COLS = 320
CELL_SIZE_M = 0.71e-3
PIXEL_SIZE_M = CELL_SIZE_M * GRID_ROWS / IMAGE_ROWS
FIELD_HEIGHT_M = GRID_ROWS * CELL_SIZE_M  # along image rows (sensor y)
FIELD_WIDTH_M = GRID_COLS * CELL_SIZE_M  # along image columns (sensor x)


def pool_to_grid(
    field: npt.NDArray[np.floating], rows: int = GRID_ROWS, cols: int = GRID_COLS
) -> npt.NDArray[np.float64]:
    """Sum-pool an HxW field (H, W multiples of rows, cols) to rows x cols cells."""
    h, w = field.shape
    if h % rows or w % cols:
        raise ValueError(f"field {h}x{w} is not a multiple of the {rows}x{cols} grid")
    return np.asarray(field, dtype=np.float64).reshape(rows, h // rows, cols, w // cols).sum(axis=(1, 3))


def grid_from_depth(depth_m: npt.NDArray[np.floating], force_pad_n: npt.ArrayLike) -> npt.NDArray[np.float64]:
    """Distribute a total pad force over the cells in proportion to the gel indentation.

    ``depth_m``: HxW indentation (m, >= 0) on a field that is a multiple of 24x32 (e.g. the 240x320 image
    grid, or 24x32 itself). ``force_pad_n``: (fx, fy, fz) total contact force on the pad in the sensor
    frame, FEATS convention (fz <= 0 when pressing). Returns 3x24x32 (shear x, shear y, normal z) N per
    cell whose channel sums equal ``force_pad_n`` (all zeros when nothing is indented).

    Pressure is taken proportional to indentation (a thin elastic layer on a rigid backing, the Winkler
    foundation model); shear follows the same weights, as friction is bounded by local pressure.
    """
    f = np.asarray(force_pad_n, dtype=np.float64).reshape(3)
    weights = pool_to_grid(np.clip(depth_m, 0.0, None))
    total = weights.sum()
    grid = np.zeros((3, GRID_ROWS, GRID_COLS), dtype=np.float64)
    if total <= 0.0:
        return grid
    w = weights / total
    for c in range(3):
        grid[c] = w * f[c]
    return grid
