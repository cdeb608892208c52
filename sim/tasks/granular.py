"""An elastic-plastic anchor for a rod stuck in a yielding medium (soil, foam).

The rod's tip is held by three springs to an *anchor* that follows the tip plastically: when a spring's
force would exceed the medium's yield force the anchor slides along, so the medium resists motion with at
most the yield force and keeps the rod where it was pushed. Three elements act at the tip:

* axial (world z): resistance to going deeper up to ``push_yield_n``, to being pulled out up to
  ``pull_yield_n``;
* lateral (world x, y): up to ``lateral_yield_n``;
* tilt (rotation about horizontal axes): up to ``tilt_yield_nm``.

All yields scale with the current depth through the caller. Forces are applied as a body wrench in
``xfrc_applied`` (about the body's centre of mass), so they are explicit: the stiffnesses are chosen well
inside the stability limit of a 2 ms step for bodies of tens of grams.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from farm_core.control.rotation import axis_angle_from_matrix, matrix_from_axis_angle
from sim.tasks.base import FloatArray


@dataclass(frozen=True)
class AnchorStiffness:
    """Spring/damper constants of the anchor (SI)."""

    axial_n_per_m: float = 1500.0
    axial_damping_ns_per_m: float = 4.0
    lateral_n_per_m: float = 1500.0
    lateral_damping_ns_per_m: float = 4.0
    tilt_nm_per_rad: float = 2.0
    tilt_damping_nms_per_rad: float = 0.01


@dataclass
class Yield:
    """Yield limits (N, N, N, N m) of the medium at the current depth."""

    push_n: float
    pull_n: float
    lateral_n: float
    tilt_nm: float


class PlasticAnchor:
    """State of one rod tip in one medium (see the module docstring)."""

    def __init__(self, stiffness: AnchorStiffness | None = None) -> None:
        self.k = stiffness or AnchorStiffness()
        self.engaged = False
        self.tip_anchor = np.zeros(3)
        self.R_anchor = np.eye(3)

    def release(self) -> None:
        """The tip left the medium."""
        self.engaged = False

    def wrench(
        self, tip_w: FloatArray, tip_vel_w: FloatArray, R: FloatArray, omega_w: FloatArray, y: Yield
    ) -> tuple[FloatArray, FloatArray]:
        """Force (N, at the tip) and torque (N m) the medium exerts, world frame; updates the anchor."""
        if not self.engaged:
            self.engaged = True
            self.tip_anchor = np.array(tip_w, dtype=np.float64)
            self.R_anchor = np.array(R, dtype=np.float64)
        k = self.k
        force = np.zeros(3)
        # axial: positive (upward) force resists pushing deeper
        s = -k.axial_n_per_m * (tip_w[2] - self.tip_anchor[2])
        if s > y.push_n:
            s = y.push_n
            self.tip_anchor[2] = tip_w[2] + y.push_n / k.axial_n_per_m
        elif s < -y.pull_n:
            s = -y.pull_n
            self.tip_anchor[2] = tip_w[2] - y.pull_n / k.axial_n_per_m
        force[2] = s - k.axial_damping_ns_per_m * tip_vel_w[2]
        # lateral
        d = tip_w[:2] - self.tip_anchor[:2]
        s_lat = -k.lateral_n_per_m * d
        mag = float(np.linalg.norm(s_lat))
        if mag > y.lateral_n > 0:
            s_lat *= y.lateral_n / mag
            self.tip_anchor[:2] = tip_w[:2] + s_lat / k.lateral_n_per_m
        force[:2] = s_lat - k.lateral_damping_ns_per_m * tip_vel_w[:2]
        # tilt (yaw is free)
        e = axis_angle_from_matrix(R @ self.R_anchor.T)
        e[2] = 0.0
        tau = -k.tilt_nm_per_rad * e
        tmag = float(np.linalg.norm(tau))
        if tmag > y.tilt_nm > 0:
            e_new = e * (y.tilt_nm / tmag)
            self.R_anchor = matrix_from_axis_angle(-e_new) @ R
            tau = -k.tilt_nm_per_rad * e_new
        om = np.array([omega_w[0], omega_w[1], 0.0])
        torque = tau - k.tilt_damping_nms_per_rad * om
        return force, torque
