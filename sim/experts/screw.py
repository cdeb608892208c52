"""Scripted screw tightener: pinch the Allen key, press it into the screw head, turn it until the fingers
feel the screw go tight, then let go."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from sim.experts.base import AIM_ERROR_M, Expert, MotionLimits, top_down
from sim.tasks.base import FloatArray
from sim.tasks.screw import key_arm_point


@dataclass(frozen=True)
class ScrewExpertConfig:
    """Grip force target (N, FEATS sign), geometry (m), turning speed and the feel of tightness.

    ``tight_feel_n``/``tight_spread_m``: the expert calls the screw tight when the pad's normal force
    (averaged over ``feel_window`` frames) departs from what it felt while the screw turned freely by more
    than this (N), or the fingers are pushed apart by more than this (m). ``binary_turn_deg``: the vision-only
    gripper cannot feel, so it turns a fixed angle (the mean of the two orientations) and opens.
    """

    grip_force_n: float = -4.0
    grasp_radius_m: float = 0.05
    press_m: float = 0.0015
    turn_speed_deg_s: float = 25.0
    max_turn_deg: float = 130.0
    tight_feel_n: float = 0.4
    tight_spread_m: float = 0.0008
    feel_window: int = 3
    baseline_s: float = 0.5
    settle_s: float = 0.6
    hold_s: float = 0.2
    release_wait_s: float = 0.5
    open_width_m: float = 0.03
    key_width_m: float = 0.005
    binary_turn_deg: float = 75.0


class ScrewExpert(Expert):
    task_name = "screw"

    def __init__(
        self, binary: bool = False, config: ScrewExpertConfig | None = None, aim_error_m: float = AIM_ERROR_M
    ) -> None:
        super().__init__(binary, aim_error_m=aim_error_m, limits=MotionLimits(speed_m_s=0.12, angular_speed_rad_s=1.0))
        self.config = config or ScrewExpertConfig()

    def _reset(self) -> None:
        self.heading0 = 0.0
        self.turned_rad = 0.0
        self.baseline: list[tuple[float, float]] = []
        self.feel_n = 0.0
        self.recent: list[float] = []

    def _tcp(self, axis_xy: FloatArray, heading: float, arm_z: float, down_m: float = 0.0) -> FloatArray:
        p = key_arm_point(axis_xy, heading, self.config.grasp_radius_m, arm_z)
        return p - np.array([0.0, 0.0, self.pad_back_m + down_m])

    def _act(self, obs: dict[str, Any], priv: dict[str, Any]) -> None:
        c = self.config
        assert self.cmd is not None
        axis = priv["axis_xy"]
        arm_z = float(priv["arm_z_w"])
        if self.phase == "start":
            self.heading0 = float(priv["key_heading_rad"])
            self.arm_z0 = arm_z
            self.release(c.open_width_m)
            self.goto("approach")
        h = self.heading0 - self.turned_rad
        R = top_down(h) if self.phase not in ("hold", "release", "retreat") else self.cmd.R
        if self.phase == "approach":
            if self.cmd.toward(self.aimed(self._tcp(axis, h, self.arm_z0) + np.array([0.0, 0.0, 0.06]), R), R):
                self.goto("align")
        elif self.phase == "align":
            if self.cmd.toward(self._tcp(axis, h, self.arm_z0) + np.array([0.0, 0.0, 0.06]), R, speed_scale=0.4):
                self.goto("descend")
        elif self.phase == "descend":
            if self.cmd.toward(self._tcp(axis, h, self.arm_z0), R, speed_scale=0.4):
                self.goto("close")
        elif self.phase == "close":
            if self.squeeze_settled(obs, c.key_width_m, c.grip_force_n, c.settle_s):
                self.goto("press")
        elif self.phase == "press":
            self.squeeze(obs, c.key_width_m, c.grip_force_n)
            if self.cmd.toward(self._tcp(axis, h, self.arm_z0, c.press_m), R, speed_scale=0.1):
                self.goto("turn")
        elif self.phase == "turn":
            self.squeeze(obs, c.key_width_m, c.grip_force_n)
            self.turned_rad += math.radians(c.turn_speed_deg_s) * self.dt
            h = self.heading0 - self.turned_rad
            self.cmd.pos = self._tcp(axis, h, self.arm_z0, c.press_m)
            self.cmd.R = top_down(h)
            self.recent.append(float(obs["force_z_n"]))
            del self.recent[: -c.feel_window]
            fz = float(np.mean(self.recent))
            w = float(obs["width_m"])
            if self.phase_t < c.baseline_s:
                self.baseline.append((fz, w))
            else:
                base_f, base_w = np.mean(self.baseline, axis=0) if self.baseline else (fz, w)
                self.feel_n = abs(fz - float(base_f))
                spread_m = w - float(base_w)
                tight = (not self.binary) and (self.feel_n > c.tight_feel_n or spread_m > c.tight_spread_m)
                done = math.degrees(self.turned_rad) >= (c.binary_turn_deg if self.binary else c.max_turn_deg)
                if tight or done:
                    # stop pushing: the hand stays where it is now
                    self.cmd.pos = np.array(obs["T_world_ee"][:3, 3])
                    self.cmd.R = np.array(obs["T_world_ee"][:3, :3])
                    self.goto("hold")
        elif self.phase == "hold":
            self.squeeze(obs, c.key_width_m, c.grip_force_n)
            if self.phase_t >= c.hold_s:
                self.goto("release")
        elif self.phase == "release":
            if self.release_waited(c.open_width_m, c.release_wait_s):
                self.goto("retreat")
        elif self.phase == "retreat":
            self.release(c.open_width_m)
            self.cmd.toward(self.cmd.pos + np.array([0.0, 0.0, 0.08]), R, speed_scale=0.5)
