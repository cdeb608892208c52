"""Grape picking: take a grape off a toothpick without crushing it or letting it slip, put it in a bowl.

Physics
-------
* The grape (a soft ellipsoid, free body) is stuck on the toothpick by a *stick force*: a stiff damped
  spring to its anchor on the toothpick, applied as ``xfrc_applied``. When the spring force exceeds the
  detachment force the grape comes off for good. Pulling it off therefore needs a grip whose friction
  (``2 * mu * squeeze``) exceeds the detachment force plus the weight: below that window the fingers
  slide off the grape (``slipped``).
* The grape is crushed for good when the squeeze (the smaller of the two finger normal forces, low-pass
  filtered over ``crush_filter_s``) exceeds the crush threshold: it flattens along the pinch axis and
  turns brown (``crushed``). A gripper that closes fully (the vision-only baseline) always crushes it.
* Success: the grape lies intact in the bowl, at rest, not touching the gripper.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import mujoco
import numpy as np

from sim.models.umi import SceneFragment
from sim.tasks import physics as ph
from sim.tasks.base import (
    FloatArray,
    GraspState,
    SimTask,
    TaskConfig,
    TaskOutcome,
    TaskState,
    grasp_state,
    jitter,
    offset,
    ring_wall_xml,
    scene_camera_xml,
)

GRAPE_RGBA = (0.52, 0.72, 0.22, 1.0)
CRUSHED_RGBA = (0.36, 0.2, 0.08, 1.0)


@dataclass(frozen=True)
class GrapeConfig(TaskConfig):
    """Grape task parameters (nominal values; ``*_rel`` are the +- relative randomisation ranges).

    Forces in N (magnitudes), lengths in m, masses in kg.
    """

    max_duration_s: float = 16.0
    grape_radius_m: float = 0.011
    grape_radius_rel: float = 0.1
    grape_mass_kg: float = 0.007
    grape_mass_rel: float = 0.15
    grape_friction: float = 0.7
    grape_friction_rel: float = 0.1
    detach_force_n: float = 1.4
    detach_force_rel: float = 0.15
    crush_force_n: float = 2.5
    crush_force_rel: float = 0.1
    crush_filter_s: float = 0.01
    stick_stiffness_n_per_m: float = 300.0
    stick_damping_ns_per_m: float = 1.5
    crushed_flatten: float = 0.45
    stand_xy_m: tuple[float, float] = (0.45, -0.06)
    bowl_xy_m: tuple[float, float] = (0.45, 0.09)
    position_range_m: float = 0.02
    toothpick_top_z_m: float = 0.09
    bowl_radius_m: float = 0.055
    bowl_wall_height_m: float = 0.03
    rest_speed_m_s: float = 0.05
    rest_time_s: float = 0.3
    slip_distance_m: float = 0.03
    grasp_min_squeeze_n: float = 0.3


@dataclass
class _GrapeState(TaskState):
    attached: bool = True
    anchor_w: FloatArray = field(default_factory=lambda: np.zeros(3))
    crushed: bool = False
    crush_time_s: float | None = None
    squeeze_filt_n: float = 0.0
    peak_squeeze_n: float = 0.0
    had_grasp: bool = False
    rest_since_s: float | None = None


def _bowl_xml(cfg: GrapeConfig) -> str:
    r, h = cfg.bowl_radius_m, cfg.bowl_wall_height_m
    parts = [
        '<body name="grape_bowl" pos="0.45 0.09 0">',
        f'<geom name="grape_bowl_bottom" type="cylinder" size="{r + 0.004:.4f} 0.002" pos="0 0 0.002" '
        'rgba="0.85 0.88 0.95 1" group="0"/>',
    ]
    parts.append(ring_wall_xml("grape_bowl_wall", r, h, n=14, overlap=1.05, z0_m=0.002, rgba="0.85 0.88 0.95 1"))
    parts.append("</body>")
    return "\n".join(parts)


class GrapeTask(SimTask):
    """The grape picking task (see the module docstring)."""

    name = "grape"
    state: _GrapeState

    def __init__(self, config: GrapeConfig | None = None) -> None:
        super().__init__()
        self.config: GrapeConfig = config or GrapeConfig()
        self.state = _GrapeState()

    def fragment(self) -> SceneFragment:
        c = self.config
        r = c.grape_radius_m
        top = c.toothpick_top_z_m
        stand = (
            '<body name="grape_stand" pos="0.45 -0.06 0">'
            '<geom name="grape_foam" type="box" size="0.022 0.022 0.015" pos="0 0 0.015" '
            'rgba="0.93 0.9 0.75 1" group="0"/>'
            f'<geom name="grape_toothpick" type="cylinder" size="0.0012 {(top - 0.03) / 2:.4f}" '
            f'pos="0 0 {(top + 0.03) / 2:.4f}" rgba="0.85 0.7 0.45 1" group="0"/>'
            "</body>"
        )
        grape = (
            f'<body name="grape_body" pos="0.45 -0.06 {top + 0.4 * r:.4f}">'
            '<freejoint name="grape_free"/>'
            f'<geom name="grape_fruit" type="ellipsoid" size="{r} {r} {r}" mass="{c.grape_mass_kg}" '
            f'rgba="{" ".join(map(str, GRAPE_RGBA))}" condim="4" priority="2" '
            f'friction="{c.grape_friction} 0.01 0.001" solref="0.01 1" solimp="0.9 0.95 0.002" group="1"/>'
            "</body>"
        )
        return SceneFragment(
            name="grape",
            worldbody="\n".join(
                [
                    stand,
                    _bowl_xml(c),
                    grape,
                    scene_camera_xml("grape_scene_cam", (0.72, -0.24, 0.24), (0.45, 0.01, 0.07)),
                ]
            ),
            contact='<exclude body1="grape_body" body2="grape_stand"/>',
        )

    def _bind(self, model: mujoco.MjModel) -> None:
        self.grape_body = ph.body_id(model, "grape_body")
        self.grape_geom = ph.geom_id(model, "grape_fruit")
        self.grape_geoms = frozenset({self.grape_geom})
        self.grape_joint = ph.joint_id(model, "grape_free")
        self.stand_body = ph.body_id(model, "grape_stand")
        self.bowl_body = ph.body_id(model, "grape_bowl")
        self.bowl_geoms = ph.bodies_geoms(model, [self.bowl_body])
        self._dt = float(model.opt.timestep)

    # -- episode --------------------------------------------------------------------------------
    def reset(self, model: mujoco.MjModel, data: mujoco.MjData, rng: np.random.Generator) -> None:
        c = self.config
        on = c.randomize
        p: dict[str, float] = {
            "radius_m": jitter(rng, c.grape_radius_m, c.grape_radius_rel, on),
            "mass_kg": jitter(rng, c.grape_mass_kg, c.grape_mass_rel, on),
            "friction": jitter(rng, c.grape_friction, c.grape_friction_rel, on),
            "detach_force_n": jitter(rng, c.detach_force_n, c.detach_force_rel, on),
            "crush_force_n": jitter(rng, c.crush_force_n, c.crush_force_rel, on),
            "stand_x": c.stand_xy_m[0] + offset(rng, c.position_range_m, on),
            "stand_y": c.stand_xy_m[1] + offset(rng, c.position_range_m, on),
            "stand_yaw": offset(rng, math.pi, on),
            "bowl_x": c.bowl_xy_m[0] + offset(rng, c.position_range_m, on),
            "bowl_y": c.bowl_xy_m[1] + offset(rng, c.position_range_m, on),
        }
        r = p["radius_m"]
        g = self.grape_geom
        model.geom_size[g] = [r, r, r]
        model.geom_rbound[g] = r
        model.geom_quat[g] = [1.0, 0.0, 0.0, 0.0]
        model.geom_rgba[g] = GRAPE_RGBA
        model.geom_friction[g, 0] = p["friction"]
        model.body_mass[self.grape_body] = p["mass_kg"]
        inertia = 0.4 * p["mass_kg"] * r * r
        model.body_inertia[self.grape_body] = [inertia, inertia, inertia]
        model.body_pos[self.stand_body] = [p["stand_x"], p["stand_y"], 0.0]
        model.body_quat[self.stand_body] = ph.quat_from_matrix(ph.rot_z(p["stand_yaw"]))
        model.body_pos[self.bowl_body] = [p["bowl_x"], p["bowl_y"], 0.0]
        anchor = np.array([p["stand_x"], p["stand_y"], c.toothpick_top_z_m + 0.4 * r])
        ph.set_free_pose(model, data, self.grape_joint, anchor, np.eye(3))
        self.state = _GrapeState(params=p, anchor_w=anchor)

    # -- physics --------------------------------------------------------------------------------
    def apply_forces(self, model: mujoco.MjModel, data: mujoco.MjData) -> None:
        st = self.state
        b = self.grape_body
        data.xfrc_applied[b] = 0.0
        if not st.attached:
            return
        c = self.config
        pos = data.xpos[b]
        va = int(model.jnt_dofadr[self.grape_joint])
        vel = data.qvel[va : va + 3]
        spring = -c.stick_stiffness_n_per_m * (pos - st.anchor_w)
        if float(np.linalg.norm(spring)) > st.params["detach_force_n"]:
            st.attached = False
            return
        data.xfrc_applied[b, :3] = spring - c.stick_damping_ns_per_m * vel
        # the toothpick also holds the grape against spinning
        data.xfrc_applied[b, 3:] = -1e-4 * data.qvel[va + 3 : va + 6]

    def grasp(self, model: mujoco.MjModel, data: mujoco.MjData) -> GraspState:
        """Finger forces on the grape now."""
        return grasp_state(model, data, self.rig, self.grape_geoms)

    def after_step(self, model: mujoco.MjModel, data: mujoco.MjData) -> None:
        st = self.state
        if st.crushed:
            return
        gs = self.grasp(model, data)
        a = min(1.0, self._dt / max(self.config.crush_filter_s, 1e-9))
        st.squeeze_filt_n += a * (gs.squeeze_n - st.squeeze_filt_n)
        st.peak_squeeze_n = max(st.peak_squeeze_n, st.squeeze_filt_n)
        if gs.squeeze_n > self.config.grasp_min_squeeze_n:
            st.had_grasp = True
        if st.squeeze_filt_n > st.params["crush_force_n"]:
            self._crush(model, data)

    def _crush(self, model: mujoco.MjModel, data: mujoco.MjData) -> None:
        """Flatten the grape along the pinch axis and turn it brown, for good."""
        st = self.state
        st.crushed = True
        st.crush_time_s = float(data.time)
        st.attached = False
        r = st.params["radius_m"]
        g = self.grape_geom
        # pinch axis (gripper x) in the grape body frame -> rotate the ellipsoid's short (z) axis onto it
        R_wb = data.xmat[self.grape_body].reshape(3, 3)
        axis_b = R_wb.T @ data.xmat[self.rig.gripper_body].reshape(3, 3)[:, 0]
        z = np.array([0.0, 0.0, 1.0])
        v = np.cross(z, axis_b)
        s, cth = float(np.linalg.norm(v)), float(z @ axis_b)
        q = np.array([1.0, 0.0, 0.0, 0.0])
        if s > 1e-9:
            ang = math.atan2(s, cth)
            q = np.concatenate([[math.cos(ang / 2)], math.sin(ang / 2) * v / s])
        flat = self.config.crushed_flatten
        model.geom_size[g] = [1.15 * r, 1.15 * r, flat * r]
        model.geom_quat[g] = q
        model.geom_rgba[g] = CRUSHED_RGBA
        st.fail("crushed", float(data.time), f"squeeze {st.squeeze_filt_n:.2f} N > {st.params['crush_force_n']:.2f} N")

    # -- judging --------------------------------------------------------------------------------
    def _in_bowl_region(self, data: mujoco.MjData) -> bool:
        p = data.xpos[self.grape_body]
        bx, by = self.state.params["bowl_x"], self.state.params["bowl_y"]
        return math.hypot(p[0] - bx, p[1] - by) < self.config.bowl_radius_m

    def check(self, model: mujoco.MjModel, data: mujoco.MjData) -> TaskOutcome | None:
        c, st = self.config, self.state
        t = float(data.time)
        if st.failure is not None:
            return self.failure_after_grace(t)
        touching = ph.in_contact(data, self.grape_geoms, self.rig.gripper_geoms)
        pos = data.xpos[self.grape_body]
        in_bowl = self._in_bowl_region(data)
        if in_bowl and not touching and not st.attached and pos[2] < c.bowl_wall_height_m:
            va = int(model.jnt_dofadr[self.grape_joint])
            speed = float(np.linalg.norm(data.qvel[va : va + 3]))
            if speed < c.rest_speed_m_s:
                if st.rest_since_s is None:
                    st.rest_since_s = t
                if t - st.rest_since_s >= c.rest_time_s:
                    return TaskOutcome(True, None, "grape intact in the bowl")
            else:
                st.rest_since_s = None
        else:
            st.rest_since_s = None
        if st.had_grasp and not touching and not in_bowl:
            dist = float(np.linalg.norm(pos - self.rig.pad_center_w(data)))
            if dist > c.slip_distance_m:
                where = "still on the toothpick" if st.attached else "dropped"
                st.fail("slipped", t, f"grape left the fingers ({where})")
                if c.failure_grace_s <= 0:
                    return TaskOutcome(False, "slipped", st.detail)
        return None

    def timeout_outcome(self, model: mujoco.MjModel, data: mujoco.MjData) -> TaskOutcome:
        recorded = self.recorded_failure()
        if recorded is not None:
            return recorded
        return TaskOutcome(False, "timeout", "grape not in the bowl when time ran out")

    def privileged(self, model: mujoco.MjModel, data: mujoco.MjData) -> dict[str, Any]:
        st = self.state
        return {
            "grape_pos_w": np.array(data.xpos[self.grape_body]),
            "radius_m": st.params["radius_m"],
            "bowl_xy": np.array([st.params["bowl_x"], st.params["bowl_y"]]),
            "attached": st.attached,
            "crushed": st.crushed,
            "squeeze_n": st.squeeze_filt_n,
            "peak_squeeze_n": st.peak_squeeze_n,
            "params": dict(st.params),
        }
