"""Plant insertion: take a plastic plant out of its holder, push it into the soil of a pot, let go.

Physics
-------
* The plant is a stem with (visual) leaves, a free body. Its stem tip is held by an elastic-plastic
  anchor (:mod:`sim.tasks.granular`) while it is inside the holder's foam or the pot's soil.
* The soil resists insertion with a force that grows with depth (``soil_push_base_n`` +
  ``soil_push_per_m`` * depth): pushing the plant in needs the fingers' friction (``2 * mu * squeeze``)
  to exceed it, so a weak grip lets the stem slide up between the fingers (``slipped``) and the plant
  ends up too shallow.
* After release the soil holds the plant where it was pushed (plastic yield), upright unless it was
  inserted at an angle or knocked over.
* Success: the plant stands in the soil, tilt under ``max_tilt_deg``, inserted at least
  ``min_depth_m``, clear of the pot rim, and released (no finger contact, gripper open).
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
    ring_wall_xml,
    scene_camera_xml,
)
from sim.tasks.granular import PlasticAnchor, Yield


@dataclass(frozen=True)
class PlantConfig(TaskConfig):
    """Plant task parameters (SI; ``*_rel`` are +- relative randomisation ranges)."""

    max_duration_s: float = 20.0
    stem_radius_m: float = 0.005
    stem_length_m: float = 0.15
    plant_mass_kg: float = 0.05
    plant_mass_rel: float = 0.15
    stem_friction: float = 0.8
    stem_friction_rel: float = 0.1
    holder_xy_m: tuple[float, float] = (0.42, -0.08)
    pot_xy_m: tuple[float, float] = (0.48, 0.09)
    position_range_m: float = 0.02
    holder_top_z_m: float = 0.04
    holder_depth_m: float = 0.03
    holder_push_n: float = 8.0
    holder_pull_n: float = 0.8
    holder_lateral_n: float = 4.0
    holder_tilt_nm: float = 0.3
    pot_inner_radius_m: float = 0.06
    pot_rim_z_m: float = 0.08
    soil_z_m: float = 0.06
    soil_push_base_n: float = 1.0
    soil_push_per_m: float = 110.0
    soil_rel: float = 0.15
    soil_pull_ratio: float = 0.35
    soil_lateral_per_m: float = 60.0
    soil_tilt_nm_per_m: float = 6.0
    min_depth_m: float = 0.03
    max_tilt_deg: float = 10.0
    rim_clearance_m: float = 0.004
    slip_distance_m: float = 0.015
    release_time_s: float = 0.5
    released_width_m: float = 0.02


@dataclass
class _PlantState(TaskState):
    had_grasp: bool = False
    grasp_offset_ee: FloatArray | None = None
    slip_m: float = 0.0
    free_since_s: float | None = None
    max_depth_m: float = 0.0


def _pot_xml(cfg: PlantConfig) -> str:
    r, h = cfg.pot_inner_radius_m, cfg.pot_rim_z_m
    parts = [
        '<body name="plant_pot" pos="0.48 0.09 0">',
        f'<geom name="plant_pot_bottom" type="cylinder" size="{r + 0.005:.4f} 0.003" pos="0 0 0.003" '
        'rgba="0.72 0.36 0.2 1" group="0"/>',
        f'<geom name="plant_soil" type="cylinder" size="{r:.4f} {(cfg.soil_z_m - 0.006) / 2:.4f}" '
        f'pos="0 0 {(cfg.soil_z_m + 0.006) / 2:.4f}" rgba="0.28 0.18 0.1 1" contype="0" conaffinity="0" group="0"/>',
    ]
    parts.append(ring_wall_xml("plant_pot_wall", r, h, n=16, overlap=1.06, z0_m=0.0, rgba="0.72 0.36 0.2 1"))
    parts.append("</body>")
    return "\n".join(parts)


def _plant_xml(cfg: PlantConfig) -> str:
    r, L = cfg.stem_radius_m, cfg.stem_length_m
    leaves = []
    for i, (z, yaw, tilt) in enumerate(
        [(0.11, 0.0, 0.9), (0.13, 2.1, 0.8), (0.15, 4.2, 0.7), (0.17, 1.0, 0.5), (0.185, 3.3, 0.4)]
    ):
        dx, dy = 0.022 * math.cos(yaw), 0.022 * math.sin(yaw)
        leaves.append(
            f'<geom name="plant_leaf{i}" type="ellipsoid" size="0.024 0.009 0.0015" pos="{dx:.4f} {dy:.4f} {z}" '
            f'euler="0 {-tilt:.3f} {yaw:.3f}" rgba="0.18 0.55 0.2 1" contype="0" conaffinity="0" mass="0.002" '
            'group="1"/>'
        )
    return "\n".join(
        [
            f'<body name="plant_body" pos="0.42 -0.08 {cfg.holder_top_z_m - cfg.holder_depth_m:.4f}">',
            '<freejoint name="plant_free"/>',
            f'<geom name="plant_stem" type="cylinder" size="{r} {L / 2:.4f}" pos="0 0 {L / 2:.4f}" '
            f'mass="{cfg.plant_mass_kg - 0.01:.4f}" rgba="0.3 0.5 0.22 1" condim="4" priority="2" '
            f'friction="{cfg.stem_friction} 0.01 0.001" group="1"/>',
            *leaves,
            "</body>",
        ]
    )


class PlantTask(SimTask):
    """The plant insertion task (see the module docstring)."""

    name = "plant"
    state: _PlantState

    def __init__(self, config: PlantConfig | None = None) -> None:
        super().__init__()
        self.config: PlantConfig = config or PlantConfig()
        self.state = _PlantState()
        self.holder_anchor = PlasticAnchor()
        self.soil_anchor = PlasticAnchor()

    def fragment(self) -> SceneFragment:
        c = self.config
        holder = (
            f'<body name="plant_holder" pos="0.42 -0.08 0">'
            f'<geom name="plant_holder_foam" type="box" size="0.025 0.025 {c.holder_top_z_m / 2:.4f}" '
            f'pos="0 0 {c.holder_top_z_m / 2:.4f}" rgba="0.25 0.45 0.75 1" group="0"/>'
            "</body>"
        )
        cam = scene_camera_xml("plant_scene_cam", (0.76, -0.26, 0.27), (0.45, 0.01, 0.08))
        return SceneFragment(
            name="plant",
            worldbody="\n".join([holder, _pot_xml(c), _plant_xml(c), cam]),
            contact='<exclude body1="plant_body" body2="plant_holder"/>',
        )

    def _bind(self, model: mujoco.MjModel) -> None:
        self.plant_body = ph.body_id(model, "plant_body")
        self.stem_geom = ph.geom_id(model, "plant_stem")
        self.plant_geoms = ph.bodies_geoms(model, [self.plant_body])
        self.plant_joint = ph.joint_id(model, "plant_free")
        self.holder_body = ph.body_id(model, "plant_holder")
        self.pot_body = ph.body_id(model, "plant_pot")
        self.wall_geoms = frozenset(
            g for g in ph.bodies_geoms(model, [self.pot_body]) if "wall" in (model.geom(g).name or "")
        )
        self._base_mass = float(model.body_mass[self.plant_body])
        self._base_inertia = np.array(model.body_inertia[self.plant_body])

    # -- episode --------------------------------------------------------------------------------
    def reset(self, model: mujoco.MjModel, data: mujoco.MjData, rng: np.random.Generator) -> None:
        c = self.config
        on = c.randomize
        p = {
            "mass_kg": jitter(rng, c.plant_mass_kg, c.plant_mass_rel, on),
            "friction": jitter(rng, c.stem_friction, c.stem_friction_rel, on),
            "soil_scale": jitter(rng, 1.0, c.soil_rel, on),
            "holder_x": c.holder_xy_m[0] + offset(rng, c.position_range_m, on),
            "holder_y": c.holder_xy_m[1] + offset(rng, c.position_range_m, on),
            "plant_yaw": offset(rng, math.pi, on),
            "pot_x": c.pot_xy_m[0] + offset(rng, c.position_range_m, on),
            "pot_y": c.pot_xy_m[1] + offset(rng, c.position_range_m, on),
        }
        scale = p["mass_kg"] / c.plant_mass_kg
        model.body_mass[self.plant_body] = self._base_mass * scale
        model.body_inertia[self.plant_body] = self._base_inertia * scale
        model.geom_friction[self.stem_geom, 0] = p["friction"]
        model.body_pos[self.holder_body] = [p["holder_x"], p["holder_y"], 0.0]
        model.body_pos[self.pot_body] = [p["pot_x"], p["pot_y"], 0.0]
        z0 = c.holder_top_z_m - c.holder_depth_m
        ph.set_free_pose(
            model, data, self.plant_joint, np.array([p["holder_x"], p["holder_y"], z0]), ph.rot_z(p["plant_yaw"])
        )
        self.state = _PlantState(params=p)
        self.holder_anchor = PlasticAnchor()
        self.soil_anchor = PlasticAnchor()

    # -- physics --------------------------------------------------------------------------------
    def stem_tip_w(self, data: mujoco.MjData) -> FloatArray:
        """World position of the stem's lower end."""
        return np.array(data.xpos[self.plant_body], dtype=np.float64)

    def stem_axis_w(self, data: mujoco.MjData) -> FloatArray:
        return np.array(data.xmat[self.plant_body].reshape(3, 3)[:, 2], dtype=np.float64)

    def depth_m(self, data: mujoco.MjData) -> float:
        """How deep the stem tip is below the soil surface, when it is inside the pot (else 0)."""
        tip = self.stem_tip_w(data)
        p = self.state.params
        if math.hypot(tip[0] - p["pot_x"], tip[1] - p["pot_y"]) > self.config.pot_inner_radius_m:
            return 0.0
        return max(0.0, self.config.soil_z_m - float(tip[2]))

    def _holder_depth_m(self, data: mujoco.MjData) -> float:
        tip = self.stem_tip_w(data)
        p = self.state.params
        if abs(tip[0] - p["holder_x"]) > 0.025 or abs(tip[1] - p["holder_y"]) > 0.025:
            return 0.0
        return max(0.0, self.config.holder_top_z_m - float(tip[2]))

    def apply_forces(self, model: mujoco.MjModel, data: mujoco.MjData) -> None:
        c, b = self.config, self.plant_body
        data.xfrc_applied[b] = 0.0
        va = int(model.jnt_dofadr[self.plant_joint])
        tip = self.stem_tip_w(data)
        vel = np.array(data.qvel[va : va + 3])  # the free joint's linear velocity is that of the body origin
        omega = np.array(data.qvel[va + 3 : va + 6])
        R = data.xmat[b].reshape(3, 3)
        omega_w = R @ omega
        force = np.zeros(3)
        torque = np.zeros(3)
        hd = self._holder_depth_m(data)
        if hd > 0.0:
            y = Yield(c.holder_push_n, c.holder_pull_n, c.holder_lateral_n, c.holder_tilt_nm)
            f, t = self.holder_anchor.wrench(tip, vel, R, omega_w, y)
            force += f
            torque += t
        else:
            self.holder_anchor.release()
        d = self.depth_m(data)
        if d > 0.0:
            s = self.state.params["soil_scale"]
            push = s * (c.soil_push_base_n + c.soil_push_per_m * d)
            y = Yield(push, c.soil_pull_ratio * push, s * c.soil_lateral_per_m * d, s * c.soil_tilt_nm_per_m * d)
            f, t = self.soil_anchor.wrench(tip, vel, R, omega_w, y)
            force += f
            torque += t
            self.state.max_depth_m = max(self.state.max_depth_m, d)
        else:
            self.soil_anchor.release()
        if np.any(force) or np.any(torque):
            com = data.xipos[b]
            data.xfrc_applied[b, :3] = force
            data.xfrc_applied[b, 3:] = torque + ph.cross3(tip - com, force)

    def after_step(self, model: mujoco.MjModel, data: mujoco.MjData) -> None:
        st = self.state
        gs = grasp_state(model, data, self.rig, self.plant_geoms)
        T = self.rig.T_world_ee(data)
        if gs.both and gs.squeeze_n > 1.0:
            rel = T[:3, :3].T @ (self.stem_tip_w(data) - T[:3, 3])
            if st.grasp_offset_ee is None:
                st.grasp_offset_ee = rel
                st.had_grasp = True
            st.slip_m = max(st.slip_m, float(np.linalg.norm(rel - st.grasp_offset_ee)))
        elif not gs.any_contact:
            st.grasp_offset_ee = None

    # -- judging --------------------------------------------------------------------------------
    def tilt_deg(self, data: mujoco.MjData) -> float:
        return math.degrees(ph.tilt_rad(data.xmat[self.plant_body].reshape(3, 3)))

    def touches_rim(self, data: mujoco.MjData) -> bool:
        """Stem in contact with the pot wall, or within ``rim_clearance_m`` of it at the soil surface."""
        if ph.in_contact(data, self.plant_geoms, self.wall_geoms):
            return True
        tip, axis = self.stem_tip_w(data), self.stem_axis_w(data)
        p = self.state.params
        c = self.config
        for z in (c.soil_z_m, c.pot_rim_z_m):
            if abs(axis[2]) < 1e-6:
                return True
            pt = tip + axis * (z - tip[2]) / axis[2]
            r = math.hypot(pt[0] - p["pot_x"], pt[1] - p["pot_y"])
            if r > c.pot_inner_radius_m - c.stem_radius_m - c.rim_clearance_m:
                return True
        return False

    def _judge_released(self, data: mujoco.MjData) -> TaskOutcome:
        c = self.config
        d = self.depth_m(data)
        tip = self.stem_tip_w(data)
        p = self.state.params
        in_pot = math.hypot(tip[0] - p["pot_x"], tip[1] - p["pot_y"]) < c.pot_inner_radius_m
        if not in_pot:
            return TaskOutcome(False, "slipped", "the plant was dropped outside the pot")
        if d < c.min_depth_m:
            return TaskOutcome(False, "not_inserted", f"inserted {d * 100:.1f} cm < {c.min_depth_m * 100:.1f} cm")
        tilt = self.tilt_deg(data)
        if tilt >= c.max_tilt_deg:
            return TaskOutcome(False, "tilted", f"tilt {tilt:.1f} deg >= {c.max_tilt_deg:.0f} deg")
        if self.touches_rim(data):
            return TaskOutcome(False, "tilted", "the plant touches the pot rim")
        return TaskOutcome(True, None, f"upright ({tilt:.1f} deg), {d * 100:.1f} cm deep, released")

    def check(self, model: mujoco.MjModel, data: mujoco.MjData) -> TaskOutcome | None:
        c, st = self.config, self.state
        t = float(data.time)
        if st.failure is not None:
            return self.failure_after_grace(t)
        if st.slip_m > c.slip_distance_m:
            st.fail("slipped", t, f"the stem slid {st.slip_m * 100:.1f} cm between the fingers")
            return None
        if not st.had_grasp:
            return None
        touching = ph.in_contact(data, self.plant_geoms, self.rig.gripper_geoms)
        if touching:
            st.free_since_s = None
            return None
        if st.free_since_s is None:
            st.free_since_s = t
        if t - st.free_since_s >= c.release_time_s:
            return self._judge_released(data)
        return None

    def timeout_outcome(self, model: mujoco.MjModel, data: mujoco.MjData) -> TaskOutcome:
        st = self.state
        recorded = self.recorded_failure()
        if recorded is not None:
            return recorded
        if st.had_grasp and self.depth_m(data) < self.config.min_depth_m:
            return TaskOutcome(False, "not_inserted", "time ran out before the plant was inserted")
        return TaskOutcome(False, "timeout", "the plant was not released in the pot when time ran out")

    def privileged(self, model: mujoco.MjModel, data: mujoco.MjData) -> dict[str, Any]:
        st = self.state
        return {
            "stem_tip_w": self.stem_tip_w(data),
            "stem_axis_w": self.stem_axis_w(data),
            "pot_xy": np.array([st.params["pot_x"], st.params["pot_y"]]),
            "holder_xy": np.array([st.params["holder_x"], st.params["holder_y"]]),
            "depth_m": self.depth_m(data),
            "max_depth_m": st.max_depth_m,
            "tilt_deg": self.tilt_deg(data),
            "soil_z_m": self.config.soil_z_m,
            "slip_m": st.slip_m,
            "params": dict(st.params),
        }
