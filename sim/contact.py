"""What the simulated gel pad feels, handed from the physics to the tactile renderer."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np
import numpy.typing as npt


@dataclass(frozen=True, slots=True)
class GelContact:
    """Contact state of one simulated GelSight pad at one instant.

    ``depth_m``: HxW float32 indentation of the gel (m, >= 0, 0 = no contact), on the sensor's 240x320
    image grid (row 0 at the top of the tactile image, the FEATS crop's field of view).
    ``grid_n``: 3x24x32 float64 ground-truth force distribution, channels (shear x, shear y, normal z), N
    per cell, FEATS sign convention (normal z negative when pressing); its sums equal MuJoCo's contact
    force on the pad.
    ``shear_m``: optional HxWx2 float32 tangential gel displacement (m) used to displace marker dots.
    """

    depth_m: npt.NDArray[np.float32]
    grid_n: npt.NDArray[np.float64]
    shear_m: npt.NDArray[np.float32] | None = None

    @property
    def total_n(self) -> npt.NDArray[np.float64]:
        """(fx, fy, fz) totals in N (grid sums)."""
        return np.asarray(self.grid_n.reshape(3, -1).sum(axis=1), dtype=np.float64)


class TactileRenderer(Protocol):
    """Turns a :class:`GelContact` into a 240x320x3 uint8 RGB GelSight Mini image (see ``sim.tactile``)."""

    def __call__(self, contact: GelContact) -> npt.NDArray[np.uint8]: ...
