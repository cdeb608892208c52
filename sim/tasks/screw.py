"""Screw tightening: turn an Allen key in a screw head until the screw is noticeably tight, then let go.

Physics
-------
* The screw is a hinge (``screw_turn``, positive = clockwise seen from above) with a running friction
  torque; past its tight angle the friction grows steeply with the angle (``tight_stiffness_nm_per_rad``),
  so the resistance rises sharply and, being friction, the screw stays where it was turned. The tight
  angle depends on which of the two relative key/screw orientations the episode drew
  (``tight_angles_deg``), so where the key ends up varies and only touch tells when it is tight.
* The L-shaped key sits in the hex socket on a slide along the screw axis (``screw_key_lift``), so it
  turns with the screw. Turning pushes the key out of the socket (cam-out: an upward force
  ``camout_n_per_nm`` times the torque the fingers apply to the key about the screw axis); it stays
  engaged only while the gripper presses it down (through the fingers' friction). Once it has risen more
  than ``engage_depth_m`` it is out of the hex for good (``disengaged``): it pops up and spins freely
  (the screw's state no longer matters: the episode has failed).
* The arm stops for safety when the external torque at its flange exceeds ``ee_torque_limit_nm``
  (``safety_stop``, checked by the environment).
* Success: the screw reached its tight angle and afterwards the gripper opened (no finger contact).
  Opening before the tight angle: ``not_tight``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import mujoco
import numpy as np

from sim.models.umi import SceneFragment
from sim.tasks import physics as ph
from sim.tasks.base import (
    FloatArray,
    SimTask,
    TaskConfig,
    TaskOutcome,
    TaskState,
    grasp_state,
    jitter,
    offset,
    scene_camera_xml,
)

HEAD_TOP_Z_M = 0.03
#: key geometry in its own frame (origin on the screw axis at the head's top face)
KEY_HALF_M = 0.0025
KEY_ARM_Z_M = 0.0225
KEY_ARM_LENGTH_M = 0.07
#: contact softness of the steel key against the gel (stiffer than MuJoCo's default)
_STEEL = 'solref="0.004 1" solimp="0.95 0.99 0.0005"'


@dataclass(frozen=True)
class ScrewConfig(TaskConfig):
    """Screw task parameters (SI; angles in degrees where named so; ``*_rel``: +- relative ranges)."""

    max_duration_s: float = 20.0
    ee_torque_limit_nm: float = 1.5
    screw_xy_m: tuple[float, float] = (0.45, -0.03)
    position_range_m: float = 0.015
    key_heading_deg: float = 60.0
    key_heading_range_deg: float = 15.0
    tight_angles_deg: tuple[float, float] = (60.0, 90.0)
    tight_angle_range_deg: float = 4.0
    running_torque_nm: float = 0.06
    running_torque_rel: float = 0.15
    tight_stiffness_nm_per_rad: float = 3.0
    tight_stiffness_rel: float = 0.15
    max_friction_nm: float = 20.0
    camout_n_per_nm: float = 6.0
    engage_depth_m: float = 0.006
    popout_n: float = 1.0
    key_mass_kg: float = 0.02
    key_friction: float = 0.7
    tight_margin_deg: float = 0.5
    release_time_s: float = 0.3
    grasp_min_squeeze_n: float = 0.5


@dataclass
class _ScrewState(TaskState):
    engaged: bool = True
    max_angle_rad: float = 0.0
    had_grasp: bool = False
    free_since_s: float | None = None


class ScrewTask(SimTask):
    """The screw tightening task (see the module docstring)."""

    name = "screw"
    state: _ScrewState

    def __init__(self, config: ScrewConfig | None = None) -> None:
        super().__init__()
        self.config: ScrewConfig = config or ScrewConfig()
        self.state = _ScrewState()

    def fragment(self) -> SceneFragment:
        c = self.config
        h, z, L = KEY_HALF_M, KEY_ARM_Z_M, KEY_ARM_LENGTH_M
        base = "\n".join(
            [
                f'<body name="screw_base" pos="{c.screw_xy_m[0]} {c.screw_xy_m[1]} 0">',
                f'<geom name="screw_block" type="box" size="0.05 0.05 {HEAD_TOP_Z_M / 2}" pos="0 0 {HEAD_TOP_Z_M / 2}" '
                'rgba="0.5 0.38 0.26 1" group="0"/>',
                f'<body name="screw_head" pos="0 0 {HEAD_TOP_Z_M}">',
                '<joint name="screw_turn" type="hinge" axis="0 0 -1" damping="0.02" armature="0.002" '
                'frictionloss="0.06" range="-0.2 3.5"/>',
                '<geom name="screw_head_geom" type="cylinder" size="0.008 0.0015" pos="0 0 0.0005" '
                'rgba="0.7 0.7 0.75 1" contype="0" conaffinity="0" mass="0.005" group="1"/>',
                '<geom name="screw_head_mark" type="box" size="0.0075 0.0008 0.0003" pos="0 0 0.0021" '
                'rgba="0.2 0.2 0.2 1" contype="0" conaffinity="0" mass="0" group="1"/>',
                '<body name="screw_key">',
                '<joint name="screw_key_lift" type="slide" axis="0 0 1" range="0 0.02" damping="0.5" '
                'solreflimit="0.004 1"/>',
                f'<geom name="screw_key_short" type="box" size="{h} {h} {(z + h + 0.008) / 2:.5f}" '
                f'pos="0 0 {(z + h - 0.008) / 2:.5f}" mass="{c.key_mass_kg * 0.3:.4f}" rgba="0.15 0.15 0.17 1" '
                f'condim="4" priority="2" friction="{c.key_friction} 0.01 0.001" {_STEEL} group="1"/>',
                f'<geom name="screw_key_long" type="capsule" size="{h} {L / 2:.5f}" pos="{L / 2 - h:.5f} 0 {z}" '
                f'euler="0 1.5707963 0" mass="{c.key_mass_kg * 0.7:.4f}" rgba="0.15 0.15 0.17 1" condim="4" '
                f'priority="2" friction="{c.key_friction} 0.01 0.001" {_STEEL} group="1"/>',
                "</body>",
                "</body>",
                "</body>",
            ]
        )
        cam = scene_camera_xml("screw_scene_cam", (0.62, -0.33, 0.3), (0.45, -0.03, 0.04))
        return SceneFragment(
            name="screw",
            worldbody="\n".join([base, cam]),
            contact='<exclude body1="screw_key" body2="screw_base"/>',
        )

    def _bind(self, model: mujoco.MjModel) -> None:
        self.base_body = ph.body_id(model, "screw_base")
        self.key_body = ph.body_id(model, "screw_key")
        self.key_geoms = ph.bodies_geoms(model, [self.key_body])
        self.turn_joint = ph.joint_id(model, "screw_turn")
        self.lift_joint = ph.joint_id(model, "screw_key_lift")
        self.turn_dof = int(model.jnt_dofadr[self.turn_joint])
        self.turn_qadr = int(model.jnt_qposadr[self.turn_joint])
        self.lift_dof = int(model.jnt_dofadr[self.lift_joint])
        self.lift_qadr = int(model.jnt_qposadr[self.lift_joint])

    # -- episode --------------------------------------------------------------------------------
    def reset(self, model: mujoco.MjModel, data: mujoco.MjData, rng: np.random.Generator) -> None:
        c = self.config
        on = c.randomize
        variant = int(rng.integers(0, 2)) if on else 0
        p = {
            "x": c.screw_xy_m[0] + offset(rng, c.position_range_m, on),
            "y": c.screw_xy_m[1] + offset(rng, c.position_range_m, on),
            "heading_deg": c.key_heading_deg + offset(rng, c.key_heading_range_deg, on),
            "orientation": float(variant),
            "tight_deg": c.tight_angles_deg[variant] + offset(rng, c.tight_angle_range_deg, on),
            "running_torque_nm": jitter(rng, c.running_torque_nm, c.running_torque_rel, on),
            "tight_stiffness_nm_per_rad": jitter(rng, c.tight_stiffness_nm_per_rad, c.tight_stiffness_rel, on),
        }
        R = ph.rot_z(math.radians(p["heading_deg"]))
        model.body_pos[self.base_body] = [p["x"], p["y"], 0.0]
        model.body_quat[self.base_body] = ph.quat_from_matrix(R)
        model.dof_frictionloss[self.turn_dof] = p["running_torque_nm"]
        data.qpos[self.turn_qadr] = 0.0
        data.qpos[self.lift_qadr] = 0.0
        self.state = _ScrewState(params=p)

    # -- physics --------------------------------------------------------------------------------
    def angle_rad(self, data: mujoco.MjData) -> float:
        """Screw rotation since the start of the episode (rad, clockwise seen from above)."""
        return float(data.qpos[self.turn_qadr])

    def lift_m(self, data: mujoco.MjData) -> float:
        """How far the key has risen out of the socket (m)."""
        return float(data.qpos[self.lift_qadr])

    def friction_nm(self, data: mujoco.MjData) -> float:
        """The screw's friction torque now (N m): running friction, steeply more past the tight angle."""
        p = self.state.params
        over = self.angle_rad(data) - math.radians(p["tight_deg"])
        f = p["running_torque_nm"] + p["tight_stiffness_nm_per_rad"] * max(0.0, over)
        return min(f, self.config.max_friction_nm)

    def drive_torque_nm(self, model: mujoco.MjModel, data: mujoco.MjData) -> float:
        """Torque (N m) the gripper applies to the key about the screw axis (positive = clockwise)."""
        axis = data.xpos[self.key_body]
        w = ph.wrench_on(model, data, self.key_geoms, np.asarray(axis, dtype=np.float64), self.rig.gripper_geoms)
        return float(-w[5])

    def apply_forces(self, model: mujoco.MjModel, data: mujoco.MjData) -> None:
        if self.state.engaged:
            model.dof_frictionloss[self.turn_dof] = self.friction_nm(data)
            tau = min(abs(self.drive_torque_nm(model, data)), self.friction_nm(data))
            data.qfrc_applied[self.lift_dof] = self.config.camout_n_per_nm * tau
        else:
            # out of the hex: nothing holds the key down any more and it pops up
            data.qfrc_applied[self.lift_dof] = self.config.popout_n

    def after_step(self, model: mujoco.MjModel, data: mujoco.MjData) -> None:
        st = self.state
        st.max_angle_rad = max(st.max_angle_rad, self.angle_rad(data))
        if st.engaged and self.lift_m(data) > self.config.engage_depth_m:
            st.engaged = False
            model.dof_frictionloss[self.turn_dof] = 0.0  # out of the hex, the key spins freely
            st.fail(
                "disengaged",
                float(data.time),
                f"the key came out of the screw head at {math.degrees(self.angle_rad(data)):.0f} deg",
            )
        gs = grasp_state(model, data, self.rig, self.key_geoms)
        if gs.both and gs.squeeze_n > self.config.grasp_min_squeeze_n:
            st.had_grasp = True

    # -- judging --------------------------------------------------------------------------------
    def is_tight(self) -> bool:
        st = self.state
        return math.degrees(st.max_angle_rad) >= st.params["tight_deg"] + self.config.tight_margin_deg

    def check(self, model: mujoco.MjModel, data: mujoco.MjData) -> TaskOutcome | None:
        c, st = self.config, self.state
        t = float(data.time)
        if st.failure is not None:
            return self.failure_after_grace(t)
        if not st.had_grasp:
            return None
        if ph.in_contact(data, self.key_geoms, self.rig.gripper_geoms):
            st.free_since_s = None
            return None
        if st.free_since_s is None:
            st.free_since_s = t
        if t - st.free_since_s < c.release_time_s:
            return None
        turned = math.degrees(st.max_angle_rad)
        if self.is_tight():
            return TaskOutcome(
                True, None, f"tight at {turned:.0f} deg (tight angle {st.params['tight_deg']:.0f}), released"
            )
        return TaskOutcome(
            False, "not_tight", f"released at {turned:.0f} deg before the tight angle {st.params['tight_deg']:.0f}"
        )

    def timeout_outcome(self, model: mujoco.MjModel, data: mujoco.MjData) -> TaskOutcome:
        recorded = self.recorded_failure()
        if recorded is not None:
            return recorded
        if not self.is_tight():
            return TaskOutcome(False, "not_tight", "time ran out before the screw was tight")
        return TaskOutcome(False, "timeout", "the screw is tight but the gripper did not let go")

    def privileged(self, model: mujoco.MjModel, data: mujoco.MjData) -> dict[str, Any]:
        st = self.state
        R = data.xmat[self.key_body].reshape(3, 3)
        return {
            "axis_xy": np.array([st.params["x"], st.params["y"]]),
            "key_pos_w": np.array(data.xpos[self.key_body]),
            "key_heading_rad": ph.yaw_rad(R),
            "arm_z_w": float(data.xpos[self.key_body][2] + R[2, 2] * KEY_ARM_Z_M),
            "angle_rad": self.angle_rad(data),
            "lift_m": self.lift_m(data),
            "engaged": st.engaged,
            "friction_nm": self.friction_nm(data),
            "params": dict(st.params),
        }


def key_arm_point(axis_xy: FloatArray, heading_rad: float, radius_m: float, z_m: float) -> FloatArray:
    """World point on the key's long arm at ``radius_m`` from the screw axis."""
    return np.array([axis_xy[0] + radius_m * math.cos(heading_rad), axis_xy[1] + radius_m * math.sin(heading_rad), z_m])
