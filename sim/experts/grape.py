"""Scripted grape picker: pinch the grape gently by feel, pull it off the toothpick, drop it in the bowl."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from sim.experts.base import AIM_ERROR_M, Expert, MotionLimits, top_down


@dataclass(frozen=True)
class GrapeExpertConfig:
    """Grip force target (N, FEATS sign), heights (m) and timing (s) of the grape expert."""

    grip_force_n: float = -1.7
    approach_height_m: float = 0.06
    lift_height_m: float = 0.07
    settle_s: float = 0.6
    release_height_m: float = 0.025
    release_wait_s: float = 0.6
    open_width_m: float = 0.05


class GrapeExpert(Expert):
    task_name = "grape"

    def __init__(
        self, binary: bool = False, config: GrapeExpertConfig | None = None, aim_error_m: float = AIM_ERROR_M
    ) -> None:
        super().__init__(binary, aim_error_m=aim_error_m, limits=MotionLimits(speed_m_s=0.15))
        self.config = config or GrapeExpertConfig()

    def _reset(self) -> None:
        self.R = top_down(0.0)
        self.grasp_xyz = np.zeros(3)

    def _tcp_for_pad(self, pad_center: np.ndarray) -> np.ndarray:
        # fingers point down: the pad centre is pad_back_m above the TCP
        return np.asarray(pad_center, dtype=np.float64) - np.array([0.0, 0.0, self.pad_back_m])

    def _act(self, obs: dict[str, Any], priv: dict[str, Any]) -> None:
        c = self.config
        assert self.cmd is not None
        grape = priv["grape_pos_w"]
        r = float(priv["radius_m"])
        bowl = priv["bowl_xy"]
        if self.phase == "start":
            self.release(c.open_width_m)
            self.goto("approach")
        above = self._tcp_for_pad(grape + np.array([0.0, 0.0, c.approach_height_m]))
        if self.phase == "approach":
            self.grasp_xyz = np.array(grape)
            if self.cmd.toward(self.aimed(above, self.R), self.R):
                self.goto("align")
        elif self.phase == "align":
            self.grasp_xyz = np.array(grape)
            if self.cmd.toward(above, self.R, speed_scale=0.4):
                self.goto("descend")
        elif self.phase == "descend":
            if self.cmd.toward(self._tcp_for_pad(self.grasp_xyz), self.R, speed_scale=0.4):
                self.goto("close")
        elif self.phase == "close":
            if self.squeeze_settled(obs, 2 * r, c.grip_force_n, c.settle_s):
                self.goto("lift")
        elif self.phase == "lift":
            self.squeeze(obs, 2 * r, c.grip_force_n)
            up = self._tcp_for_pad(self.grasp_xyz + np.array([0.0, 0.0, c.lift_height_m]))
            if self.cmd.toward(up, self.R, speed_scale=0.3):
                self.goto("carry")
        elif self.phase == "carry":
            self.squeeze(obs, 2 * r, c.grip_force_n)
            above = np.array([bowl[0], bowl[1], self.grasp_xyz[2] + c.lift_height_m])
            if self.cmd.toward(self._tcp_for_pad(above), self.R, speed_scale=0.6):
                self.goto("lower")
        elif self.phase == "lower":
            self.squeeze(obs, 2 * r, c.grip_force_n)
            low = np.array([bowl[0], bowl[1], r + c.release_height_m])
            if self.cmd.toward(self._tcp_for_pad(low), self.R, speed_scale=0.5):
                self.goto("release")
        elif self.phase == "release":
            if self.release_waited(c.open_width_m, c.release_wait_s):
                self.goto("retreat")
        elif self.phase == "retreat":
            self.release(c.open_width_m)
            self.cmd.toward(self.cmd.pos * np.array([1.0, 1.0, 0.0]) + np.array([0.0, 0.0, 0.15]), self.R)
