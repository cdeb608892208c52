"""Output normalisation of the FEATS network.

The network predicts each grid channel normalised by a per-channel min/max: shear x and y mapped to
[-1, 1], normal z mapped to [0, 1]. The min/max come from a normalisation file:

* a FEATS normalisation file (``.npy``, a pickled dict with keys ``grid_x``, ``grid_y``, ``grid_z`` each
  ``{"min": ..., "max": ...}``; other keys such as ``gs_img``/``f_x`` are ignored) as written by the FEATS
  reference code — loaded with ``allow_pickle`` because that is its format;
* our own JSON file with the same keys (``{"grid_x": {"min": .., "max": ..}, ...}``), or the
  ``"normalization"`` member of a checkpoint's JSON config.
"""

from __future__ import annotations

import json
import pickle
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar

import numpy as np
import torch

from farm_core.errors import DataError

GRID_KEYS = ("grid_x", "grid_y", "grid_z")
#: normalised ranges of the network outputs per channel (FEATS: shear to [-1, 1], normal to [0, 1])
NORMALISED_RANGES: tuple[tuple[float, float], ...] = ((-1.0, 1.0), (-1.0, 1.0), (0.0, 1.0))

T = TypeVar("T", np.ndarray, torch.Tensor)


@dataclass(frozen=True)
class ForceNormalization:
    """Per-channel (shear x, shear y, normal z) min/max of the force grid in N per cell."""

    grid_min: tuple[float, float, float]
    grid_max: tuple[float, float, float]
    source: str = "<memory>"

    def __post_init__(self) -> None:
        for c, (lo, hi) in enumerate(zip(self.grid_min, self.grid_max, strict=True)):
            if not np.isfinite(lo) or not np.isfinite(hi) or hi <= lo:
                raise DataError(f"{self.source}: {GRID_KEYS[c]} needs finite min < max, got min={lo} max={hi}")

    def _coeffs(self) -> tuple[np.ndarray, np.ndarray]:
        """Per-channel scale and offset with ``grid = out * scale + offset``."""
        lo = np.asarray(self.grid_min, dtype=np.float64)
        hi = np.asarray(self.grid_max, dtype=np.float64)
        r0 = np.array([r[0] for r in NORMALISED_RANGES])
        r1 = np.array([r[1] for r in NORMALISED_RANGES])
        scale = (hi - lo) / (r1 - r0)
        offset = lo - r0 * scale
        return scale, offset

    def unnormalize(self, out: T) -> T:
        """Network output (..., 3, H, W) -> force grid in N per cell."""
        scale, offset = self._coeffs()
        if isinstance(out, torch.Tensor):
            s = torch.as_tensor(scale, dtype=out.dtype, device=out.device).view(3, 1, 1)
            o = torch.as_tensor(offset, dtype=out.dtype, device=out.device).view(3, 1, 1)
            return out * s + o
        return (out * scale.reshape(3, 1, 1) + offset.reshape(3, 1, 1)).astype(out.dtype, copy=False)

    def normalize(self, grid: T) -> T:
        """Force grid (..., 3, H, W) in N per cell -> normalised network target."""
        scale, offset = self._coeffs()
        if isinstance(grid, torch.Tensor):
            s = torch.as_tensor(scale, dtype=grid.dtype, device=grid.device).view(3, 1, 1)
            o = torch.as_tensor(offset, dtype=grid.dtype, device=grid.device).view(3, 1, 1)
            return (grid - o) / s
        return ((grid - offset.reshape(3, 1, 1)) / scale.reshape(3, 1, 1)).astype(grid.dtype, copy=False)

    def to_dict(self) -> dict[str, dict[str, float]]:
        """The JSON form: ``{"grid_x": {"min": .., "max": ..}, "grid_y": ..., "grid_z": ...}``."""
        return {
            k: {"min": float(lo), "max": float(hi)}
            for k, lo, hi in zip(GRID_KEYS, self.grid_min, self.grid_max, strict=True)
        }

    @classmethod
    def from_mapping(cls, data: Mapping[str, Any], source: str) -> ForceNormalization:
        """From a mapping with keys grid_x/grid_y/grid_z each holding min and max."""
        missing = [k for k in GRID_KEYS if k not in data]
        if missing:
            raise DataError(
                f"{source}: normalisation lacks {', '.join(missing)}; expected keys grid_x, grid_y, grid_z "
                "each with 'min' and 'max' (N per cell)"
            )
        lo, hi = [], []
        for k in GRID_KEYS:
            entry = data[k]
            if not isinstance(entry, Mapping) or "min" not in entry or "max" not in entry:
                raise DataError(f"{source}: '{k}' must be a mapping with 'min' and 'max', got {entry!r}")
            lo.append(float(np.asarray(entry["min"])))
            hi.append(float(np.asarray(entry["max"])))
        return cls((lo[0], lo[1], lo[2]), (hi[0], hi[1], hi[2]), source=source)

    def save_json(self, path: str | Path) -> None:
        Path(path).write_text(json.dumps(self.to_dict(), indent=2) + "\n")


def load_normalization(path: str | Path) -> ForceNormalization:
    """Load a FEATS ``.npy`` normalisation file or a JSON one (plain, or a checkpoint config with a
    ``"normalization"`` member)."""
    p = Path(path)
    if not p.is_file():
        raise DataError(f"normalisation file '{p}' does not exist (a FEATS .npy or a JSON file with grid_x/y/z)")
    if p.suffix == ".npy":
        try:
            obj: Any = np.load(p, allow_pickle=True)
        except (ValueError, OSError, EOFError, pickle.UnpicklingError) as err:
            raise DataError(f"'{p}' is not a FEATS normalisation file: {err}") from err
        is_0d_object = isinstance(obj, np.ndarray) and obj.dtype == object and obj.shape == ()
        data = obj.item() if is_0d_object else obj
        if not isinstance(data, Mapping):
            raise DataError(f"'{p}' holds {type(data).__name__}, expected a pickled dict with grid_x/grid_y/grid_z")
        return ForceNormalization.from_mapping(data, str(p))
    try:
        data = json.loads(p.read_text())
    except json.JSONDecodeError as err:
        raise DataError(f"'{p}' is not valid JSON: {err}") from err
    if isinstance(data, Mapping) and "normalization" in data:
        data = data["normalization"]
    if not isinstance(data, Mapping):
        raise DataError(f"'{p}' must hold a JSON object with grid_x, grid_y, grid_z")
    return ForceNormalization.from_mapping(data, str(p))
