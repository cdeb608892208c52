"""The linear map between grip width (m) and gripper motor position (ticks).

``ticks = ticks_at_zero + ticks_per_m * width_m``. The map is fitted by least squares from a slow closing
sweep (``farm_core.calibration.width_fit``); this module only holds and applies it.
"""

from __future__ import annotations

from dataclasses import dataclass

from farm_core.errors import CalibrationError


@dataclass(frozen=True, slots=True)
class WidthMap:
    """Linear width<->ticks calibration; ``ticks_per_m`` is usually negative (ticks grow when closing)."""

    ticks_at_zero: float
    ticks_per_m: float
    min_width_m: float = 0.0
    max_width_m: float = 0.09

    def __post_init__(self) -> None:
        if abs(self.ticks_per_m) < 1e-9:
            raise CalibrationError("width map has ticks_per_m == 0: recalibrate the gripper")
        if not self.max_width_m > self.min_width_m:
            raise CalibrationError("width map needs max_width_m > min_width_m")

    def ticks(self, width_m: float) -> int:
        """Goal position in ticks for ``width_m`` (clamped to the mechanical range)."""
        w = min(max(width_m, self.min_width_m), self.max_width_m)
        return round(self.ticks_at_zero + self.ticks_per_m * w)

    def width_m(self, ticks: float) -> float:
        """Finger gap in metres for a motor position in ticks (not clamped)."""
        return (ticks - self.ticks_at_zero) / self.ticks_per_m
