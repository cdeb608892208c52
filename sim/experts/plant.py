"""Scripted plant inserter: side grasp on the stem, firm grip by feel, push into the soil, let go."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from farm_core.control.rotation import matrix_from_axis_angle
from sim.experts.base import AIM_ERROR_M, Expert, MotionLimits
from sim.tasks.base import FloatArray

#: fingers horizontal, approaching along world +x, pinching along world y (gel pad on the -y side), the
#: wrist camera above the fingers (gripper y = world -z)
SIDE_GRASP_R = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


@dataclass(frozen=True)
class PlantExpertConfig:
    """Grip force target (N, FEATS sign), geometry (m) and timing (s) of the plant expert.

    ``tilt_deg`` (tilt the wrist about the approach axis while carrying and inserting) and ``pot_offset_m``
    (aim this far off the pot centre, along world y) are 0 for the expert; other values script the
    ``tilted`` failure and a stem against the rim.
    """

    grip_force_n: float = -6.0
    pinch_height_m: float = 0.085
    stem_diameter_m: float = 0.01
    standoff_m: float = 0.08
    lift_m: float = 0.1
    insert_depth_m: float = 0.045
    insert_speed_scale: float = 0.2
    settle_s: float = 0.6
    release_wait_s: float = 0.6
    open_width_m: float = 0.05
    tilt_deg: float = 0.0
    pot_offset_m: float = 0.0


class PlantExpert(Expert):
    task_name = "plant"

    def __init__(
        self, binary: bool = False, config: PlantExpertConfig | None = None, aim_error_m: float = AIM_ERROR_M
    ) -> None:
        super().__init__(binary, aim_error_m=aim_error_m, limits=MotionLimits(speed_m_s=0.15))
        self.config = config or PlantExpertConfig()

    def _reset(self) -> None:
        self.R = SIDE_GRASP_R
        self.tip_from_tcp = np.zeros(3)
        self.pinch = np.zeros(3)

    def _tcp_for_pinch(self, pinch_w: FloatArray) -> FloatArray:
        # the pad centre lies pad_back_m behind the TCP along the approach axis (world +x)
        return np.asarray(pinch_w, dtype=np.float64) + self.pad_back_m * self.R[:, 2]

    def _act(self, obs: dict[str, Any], priv: dict[str, Any]) -> None:
        c = self.config
        assert self.cmd is not None
        tip = priv["stem_tip_w"]
        pot = priv["pot_xy"]
        app = self.R[:, 2]
        if self.phase == "start":
            self.release(c.open_width_m)
            self.pinch = tip + np.array([0.0, 0.0, c.pinch_height_m])
            self.goto("pregrasp")
        if self.phase == "pregrasp":
            if self.cmd.toward(self.aimed(self._tcp_for_pinch(self.pinch) - c.standoff_m * app, self.R), self.R):
                self.goto("align")
        elif self.phase == "align":
            if self.cmd.toward(self._tcp_for_pinch(self.pinch) - c.standoff_m * app, self.R, speed_scale=0.4):
                self.goto("approach")
        elif self.phase == "approach":
            if self.cmd.toward(self._tcp_for_pinch(self.pinch), self.R, speed_scale=0.4):
                self.goto("close")
        elif self.phase == "close":
            if self.squeeze_settled(obs, c.stem_diameter_m, c.grip_force_n, c.settle_s):
                self.goto("lift")
        elif self.phase == "lift":
            self.squeeze(obs, c.stem_diameter_m, c.grip_force_n)
            if self.cmd.toward(
                self._tcp_for_pinch(self.pinch) + np.array([0.0, 0.0, c.lift_m]), self.R, speed_scale=0.4
            ):
                self.tip_from_tcp = tip - obs["T_world_ee"][:3, 3]
                self.goto("carry")
        elif self.phase == "carry":
            self.squeeze(obs, c.stem_diameter_m, c.grip_force_n)
            if c.tilt_deg:
                self.R = matrix_from_axis_angle(np.radians(c.tilt_deg) * np.array([1.0, 0.0, 0.0])) @ SIDE_GRASP_R
            z = self.cmd.pos[2]
            aim = np.array([pot[0], pot[1] + c.pot_offset_m, 0.0])
            goal = aim - self.tip_from_tcp * np.array([1.0, 1.0, 0.0]) + np.array([0.0, 0.0, z])
            if self.cmd.toward(goal, self.R, speed_scale=0.6):
                self.tip_from_tcp = tip - obs["T_world_ee"][:3, 3]
                self.goto("insert")
        elif self.phase == "insert":
            self.squeeze(obs, c.stem_diameter_m, c.grip_force_n)
            soil_z = float(priv["soil_z_m"])
            goal = self.cmd.pos.copy()
            goal[2] = soil_z - c.insert_depth_m - self.tip_from_tcp[2]
            if self.cmd.toward(goal, self.R, speed_scale=c.insert_speed_scale):
                self.goto("hold")
        elif self.phase == "hold":
            self.squeeze(obs, c.stem_diameter_m, c.grip_force_n)
            if self.phase_t >= 0.3:
                self.goto("release")
        elif self.phase == "release":
            if self.release_waited(c.open_width_m, c.release_wait_s):
                self.goto("retreat")
        elif self.phase == "retreat":
            self.release(c.open_width_m)
            back = self.cmd.pos - 0.1 * app
            if self.phase_t > 1.0:
                back = back + np.array([0.0, 0.0, 0.1])
            self.cmd.toward(back, self.R, speed_scale=0.5)
