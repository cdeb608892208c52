"""MJCF of the simulated FARM rig: the Actuated UMI gripper on a Cartesian-impedance "arm", a GelSight Mini
pad, a D405-like wrist camera seeing two ArUco markers, a table and lights. Generated as a string.

Frames (all SI units)
---------------------
* ``world``: z up; the table top is the plane z = 0 (``TABLE_Z_M``); the robot base is the world frame.
* ``gripper`` body (= the end effector / TCP frame ``ee``): origin midway between the fingertips; +z is the
  approach direction (the fingers point along +z); +x points from the right finger to the left finger
  (the slide axis); +y = z x x. The arm holds this body; ``T_world_ee`` is its pose.
* gel sensor frame (on the left finger, ``gel_cam`` looks through it): x along tactile image columns
  (= gripper +z, toward the fingertip), y along image rows (= gripper +y), z normal out of the gel
  (= gripper -x, toward the right finger). FEATS sign: a pressing normal force has fz < 0.

Names other code may rely on are the module constants (``GRIPPER_BODY``, ``PAD_GEOM``, ``GEL_SITE``,
``FLANGE_SITE`` ...).

Adding scene objects (the tasks API)
------------------------------------
``build_scene_xml(config, fragments)`` / ``build_model(config, fragments)`` accept any number of
:class:`SceneFragment`; each field is raw MJCF inserted verbatim inside the matching top-level element:

* ``assets``    -> inside ``<asset>`` (textures, materials, meshes; file paths should be absolute)
* ``defaults``  -> inside the top-level ``<default>`` (use your own ``<default class="...">``)
* ``worldbody`` -> inside ``<worldbody>`` (bodies with free joints, static fixtures, sites, cameras)
* ``equality``, ``actuator``, ``contact``, ``sensor``, ``tendon``, ``keyframe`` -> inside those elements

Rules: prefix every name with your task name (``grape_*``); keep task geoms in geom groups 0-2 (group 3
is the gripper, hidden from the gel depth camera; groups 4-5 are unused); objects must lie on or above the
table (z >= 0). Object initial poses are best set in a reset hook (``SimWorld.add_reset_hook``) rather than
by keyframes, since the world owns the gripper's initial state. Example::

    frag = SceneFragment(
        name="box",
        worldbody='<body name="box_obj" pos="0.5 0 0.02"><freejoint/>'
        '<geom type="box" size="0.02 0.02 0.02" mass="0.05" rgba="0.8 0.2 0.2 1"/></body>',
    )
    model = build_model(GripperModelConfig(), [frag])
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import mujoco
import numpy as np

from farm_core.cache import cache_dir
from sim.gel_pad import FIELD_HEIGHT_M, FIELD_WIDTH_M

GRIPPER_BODY = "gripper"
MOCAP_BODY = "ee_target"
ARM_WELD = "arm_weld"
LEFT_FINGER_BODY = "finger_left"
RIGHT_FINGER_BODY = "finger_right"
LEFT_JOINT = "finger_left_slide"
RIGHT_JOINT = "finger_right_slide"
GRIPPER_ACTUATOR = "gripper_motor"
GRIPPER_ACTUATOR_GROUP = 1
PAD_GEOM = "gel_pad"
DUMMY_PAD_GEOM = "dummy_pad"
GEL_CAMERA = "gel_cam"
WRIST_CAMERA = "wrist_cam"
TCP_SITE = "tcp"
#: site at the gel pad centre, oriented as the gel sensor frame (x image columns, y image rows, z out of the gel)
GEL_SITE = "gel_site"
#: the arm flange, where the gripper mounts on the arm and the arm's torque limit is evaluated: a site on the
#: approach axis ``FLANGE_BACK_M`` behind the TCP (gripper frame ``(0, 0, -FLANGE_BACK_M)``), axes as the TCP's
FLANGE_SITE = "flange"
FLANGE_BACK_M = 0.205
FLANGE_GEOM = "gripper_flange"
MARKER_GEOMS = ("aruco_0", "aruco_1")
GRIPPER_GEOM_GROUP = 3
TABLE_Z_M = 0.0

#: ArUco dictionary of the finger markers (cv2.aruco predefined dictionary name)
ARUCO_DICT_NAME = "DICT_4X4_50"
ARUCO_IDS = (0, 1)


@dataclass(frozen=True)
class GripperModelConfig:
    """Geometry and dynamics of the simulated Actuated UMI gripper and wrist camera.

    Widths are the gap between the gel surface and the dummy pad surface. ``motor_force_max_n`` caps the
    position actuator (the XL430's internal PD stand-in) on the left finger joint; the belt coupling
    (an equality) drives the right finger. ``marker_size_m`` is the black square of each ArUco marker (the
    plate adds a one-module white margin); ``marker_offset_m`` is the lateral distance from a finger's
    contact surface to its marker centre, so ``width = marker distance - 2 * marker_offset_m``.
    """

    max_width_m: float = 0.088
    pad_thickness_m: float = 0.004
    finger_thickness_m: float = 0.006
    finger_height_m: float = 0.019
    finger_length_m: float = 0.075
    pad_tip_margin_m: float = 0.002
    finger_mass_kg: float = 0.05
    gripper_mass_kg: float = 0.7
    spring_stiffness_n_per_m: float = 15.0
    joint_damping_ns_per_m: float = 2.0
    motor_kp_n_per_m: float = 5000.0
    motor_kv_ns_per_m: float = 35.0
    motor_force_max_n: float = 60.0
    pad_friction: float = 1.0
    pad_solref: tuple[float, float] = (0.01, 1.0)
    pad_solimp: tuple[float, float, float] = (0.9, 0.95, 0.002)
    marker_size_m: float = 0.012
    marker_offset_m: float = 0.009
    marker_plate_z_m: float = -0.0905
    camera_pos_m: tuple[float, float, float] = (0.0, -0.045, -0.165)
    camera_look_at_m: tuple[float, float, float] = (0.0, 0.0, 0.02)
    camera_fovy_deg: float = 58.0
    weld_solref: tuple[float, float] = (0.02, 1.0)
    timestep_s: float = 0.002
    native_width_px: int = 848
    native_height_px: int = 480

    @property
    def stroke_per_finger_m(self) -> float:
        """Travel of each finger's slide joint from open (0) to closed."""
        return self.max_width_m / 2.0


@dataclass(frozen=True)
class SceneFragment:
    """Raw MJCF snippets a task adds to the scene; each goes inside the top-level element of its name."""

    name: str
    assets: str = ""
    defaults: str = ""
    worldbody: str = ""
    equality: str = ""
    actuator: str = ""
    contact: str = ""
    sensor: str = ""
    tendon: str = ""
    keyframe: str = ""


def asset_cache_dir() -> Path:
    """Folder for generated textures: ``$FARM_CACHE_DIR/sim_assets`` or ``~/.cache/farm-lab/sim_assets``."""
    return cache_dir("sim_assets")


def aruco_marker_png(marker_id: int, module_px: int = 16) -> Path:
    """PNG of ArUco marker ``marker_id`` (DICT_4X4_50) with a one-module white margin; generated once.

    The image is (4 + 2 border + 2 margin) modules = 8 * ``module_px`` pixels square, RGB.
    """
    import cv2

    path = asset_cache_dir() / f"aruco_4x4_50_id{marker_id}_{module_px}px.png"
    if path.is_file():
        return path
    dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, ARUCO_DICT_NAME))
    marker = cv2.aruco.generateImageMarker(dictionary, marker_id, 6 * module_px, borderBits=1)
    img = np.full((8 * module_px, 8 * module_px), 255, dtype=np.uint8)
    img[module_px : 7 * module_px, module_px : 7 * module_px] = marker
    tmp = path.with_suffix(f".tmp{os.getpid()}.png")
    cv2.imwrite(str(tmp), cv2.cvtColor(img, cv2.COLOR_GRAY2BGR))
    tmp.replace(path)
    return path


def _v(values: Sequence[float]) -> str:
    return " ".join(f"{float(x):.6g}" for x in values)


def _camera_xyaxes(pos: Sequence[float], look_at: Sequence[float]) -> str:
    """xyaxes for a camera at ``pos`` looking at ``look_at`` with image-right = +x and image-up ~ -y."""
    p = np.asarray(pos, dtype=float)
    view = np.asarray(look_at, dtype=float) - p
    view /= np.linalg.norm(view)
    right = np.array([1.0, 0.0, 0.0])
    right -= view * float(right @ view)
    right /= np.linalg.norm(right)
    up = np.cross(-view, right)  # camera y = z x x with camera z = -view
    return _v([*right, *up])


def _finger_xml(cfg: GripperModelConfig, side: str) -> str:
    """One finger body; ``side`` is "left" (+x, gel pad, marker id 0) or "right" (-x, dummy pad, id 1)."""
    s = 1.0 if side == "left" else -1.0
    name = LEFT_FINGER_BODY if side == "left" else RIGHT_FINGER_BODY
    joint = LEFT_JOINT if side == "left" else RIGHT_JOINT
    pad_name = PAD_GEOM if side == "left" else DUMMY_PAD_GEOM
    marker_id = ARUCO_IDS[0] if side == "left" else ARUCO_IDS[1]
    marker_geom = MARKER_GEOMS[0] if side == "left" else MARKER_GEOMS[1]
    pt, ft, fh, fl = cfg.pad_thickness_m, cfg.finger_thickness_m, cfg.finger_height_m, cfg.finger_length_m
    pad_cz = -(cfg.pad_tip_margin_m + FIELD_WIDTH_M / 2.0)
    tip_z = cfg.pad_tip_margin_m * 0.5
    finger_cz = tip_z - fl / 2.0
    back_z = tip_z - fl
    mount_z0, mount_z1 = cfg.marker_plate_z_m + 0.0005, back_z
    plate_half = cfg.marker_size_m * 8.0 / 6.0 / 2.0
    pad_rgba = "0.85 0.85 0.8 1" if side == "left" else "0.35 0.35 0.38 1"
    parts = [
        f'<body name="{name}" pos="{_v([s * cfg.max_width_m / 2.0, 0, 0])}" gravcomp="1">',
        f'<joint name="{joint}" type="slide" axis="{_v([-s, 0, 0])}" range="0 {cfg.stroke_per_finger_m:.6g}" '
        f'limited="true" stiffness="{cfg.spring_stiffness_n_per_m:.6g}" springref="0" '
        f'damping="{cfg.joint_damping_ns_per_m:.6g}" armature="0.02"/>',
        f'<inertial pos="{_v([s * (pt + ft / 2), 0, finger_cz])}" mass="{cfg.finger_mass_kg:.6g}" '
        'diaginertia="2e-5 2e-5 5e-6"/>',
        f'<geom name="{pad_name}" class="gripper" type="box" pos="{_v([s * pt / 2, 0, pad_cz])}" '
        f'size="{_v([pt / 2, FIELD_HEIGHT_M / 2, FIELD_WIDTH_M / 2])}" rgba="{pad_rgba}" '
        f'friction="{cfg.pad_friction:.6g} 0.005 0.0001" solref="{_v(cfg.pad_solref)}" '
        f'solimp="{_v(cfg.pad_solimp)}" priority="1"/>',
        f'<geom name="{name}_plate" class="gripper" type="box" pos="{_v([s * (pt + ft / 2), 0, finger_cz])}" '
        f'size="{_v([ft / 2, fh / 2, fl / 2])}" material="finger_mat"/>',
        f'<geom name="{name}_mount" class="gripper_visual" type="box" '
        f'pos="{_v([s * (pt + ft / 2), 0, (mount_z0 + mount_z1) / 2])}" '
        f'size="{_v([ft / 2, fh / 2, abs(mount_z1 - mount_z0) / 2])}" material="finger_mat"/>',
        f'<geom name="{marker_geom}" class="gripper_visual" type="box" '
        f'pos="{_v([s * cfg.marker_offset_m, 0, cfg.marker_plate_z_m])}" xyaxes="1 0 0 0 -1 0" '
        f'size="{_v([plate_half, plate_half, 0.0005])}" material="aruco{marker_id}_mat"/>',
    ]
    if side == "left":
        # the gel camera sits at the back face of the pad and looks out through the gel (like GelSight's)
        parts.append(
            f'<camera name="{GEL_CAMERA}" pos="{_v([pt, 0, pad_cz])}" xyaxes="0 0 1 0 -1 0" '
            f'projection="orthographic" fovy="{FIELD_HEIGHT_M:.6g}"/>'
        )
        parts.append(f'<site name="{GEL_SITE}" pos="{_v([0, 0, pad_cz])}" xyaxes="0 0 1 0 1 0" size="0.001"/>')
    parts.append("</body>")
    return "\n".join(parts)


def _gripper_xml(cfg: GripperModelConfig) -> str:
    cam_xyaxes = _camera_xyaxes(cfg.camera_pos_m, cfg.camera_look_at_m)
    cx, cy, cz = cfg.camera_pos_m
    return "\n".join(
        [
            f'<body name="{MOCAP_BODY}" mocap="true" pos="0.45 0 0.25" xyaxes="0 1 0 1 0 0"/>',
            f'<body name="{GRIPPER_BODY}" pos="0.45 0 0.25" xyaxes="0 1 0 1 0 0" gravcomp="1">',
            '<freejoint name="gripper_free"/>',
            f'<inertial pos="0 0.01 -0.14" mass="{cfg.gripper_mass_kg:.6g}" diaginertia="0.002 0.002 0.0015"/>',
            f'<site name="{TCP_SITE}" pos="0 0 0" size="0.002"/>',
            f'<site name="{FLANGE_SITE}" pos="{_v([0, 0, -FLANGE_BACK_M])}" size="0.002" group="5"/>',
            '<geom name="gripper_housing" class="gripper" type="box" pos="0 0.022 -0.15" '
            'size="0.065 0.017 0.05" material="housing_mat"/>',
            '<geom name="gripper_rail" class="gripper_visual" type="box" pos="0 0.018 -0.095" '
            'size="0.07 0.006 0.005" material="housing_mat"/>',
            f'<geom name="{FLANGE_GEOM}" class="gripper_visual" type="cylinder" '
            f'pos="{_v([0, 0.022, -FLANGE_BACK_M])}" size="0.035 0.005" material="housing_mat"/>',
            f'<geom name="d405_body" class="gripper_visual" type="box" pos="{_v([cx, cy, cz - 0.0115])}" '
            'size="0.021 0.0115 0.011" rgba="0.1 0.1 0.12 1"/>',
            f'<camera name="{WRIST_CAMERA}" pos="{_v(cfg.camera_pos_m)}" xyaxes="{cam_xyaxes}" '
            f'fovy="{cfg.camera_fovy_deg:.6g}"/>',
            _finger_xml(cfg, "left"),
            _finger_xml(cfg, "right"),
            "</body>",
        ]
    )


def _room_xml() -> str:
    """Lab walls and ceiling around the table (visual only; cheaper to render than a skybox)."""
    walls = [
        ("wall_front", "1.5 0 1", "0 -1 0 0 0 1", "0.78 0.78 0.75 1"),
        ("wall_back", "-1.5 0 1", "0 1 0 0 0 1", "0.74 0.75 0.78 1"),
        ("wall_left", "0 1.5 1", "1 0 0 0 0 1", "0.76 0.76 0.74 1"),
        ("wall_right", "0 -1.5 1", "-1 0 0 0 0 1", "0.72 0.74 0.76 1"),
        ("ceiling", "0 0 2", "1 0 0 0 -1 0", "0.85 0.85 0.85 1"),
    ]
    return "\n".join(
        f'  <geom name="{n}" type="plane" pos="{p}" xyaxes="{xy}" size="1.5 1.5 0.05" rgba="{c}" '
        'contype="0" conaffinity="0" group="2"/>'
        for n, p, xy, c in walls
    )


def build_scene_xml(config: GripperModelConfig | None = None, fragments: Sequence[SceneFragment] = ()) -> str:
    """The full MJCF of the rig plus ``fragments`` (see the module docstring for the insertion points)."""
    cfg = config or GripperModelConfig()
    frag = list(fragments)
    names = [f.name for f in frag]
    if len(set(names)) != len(names):
        raise ValueError(f"scene fragments must have unique names, got {names}")

    def join(field: str) -> str:
        return "\n".join(getattr(f, field) for f in frag if getattr(f, field))

    aruco = [aruco_marker_png(i) for i in ARUCO_IDS]
    stroke = cfg.stroke_per_finger_m
    return f"""<mujoco model="farm_rig">
<compiler angle="radian" autolimits="true"/>
<option timestep="{cfg.timestep_s:.6g}" integrator="implicitfast" cone="elliptic" impratio="10"/>
<statistic extent="1" center="0.45 0 0.15"/>
<visual>
  <quality shadowsize="0" offsamples="0"/>
  <global offwidth="{cfg.native_width_px}" offheight="{cfg.native_height_px}"/>
  <map znear="0.001" zfar="10"/>
  <headlight ambient="0.35 0.35 0.35" diffuse="0.5 0.5 0.5" specular="0.1 0.1 0.1"/>
</visual>
<asset>
  <texture name="table_tex" type="2d" builtin="checker" rgb1="0.62 0.5 0.38" rgb2="0.58 0.46 0.34"
    width="256" height="256"/>
  <material name="table_mat" texture="table_tex" texrepeat="8 8" reflectance="0"/>
  <material name="housing_mat" rgba="0.2 0.2 0.22 1"/>
  <material name="finger_mat" rgba="0.9 0.55 0.15 1"/>
  <texture name="aruco0_tex" type="2d" file="{aruco[0]}"/>
  <texture name="aruco1_tex" type="2d" file="{aruco[1]}"/>
  <material name="aruco0_mat" texture="aruco0_tex" texuniform="false" rgba="1 1 1 1" specular="0" shininess="0"/>
  <material name="aruco1_mat" texture="aruco1_tex" texuniform="false" rgba="1 1 1 1" specular="0" shininess="0"/>
{join("assets")}
</asset>
<default>
  <default class="gripper">
    <geom group="{GRIPPER_GEOM_GROUP}" contype="1" conaffinity="1" condim="3"/>
  </default>
  <default class="gripper_visual">
    <geom group="{GRIPPER_GEOM_GROUP}" contype="0" conaffinity="0" mass="0"/>
  </default>
{join("defaults")}
</default>
<worldbody>
  <light name="top" pos="0.4 0 1.5" dir="0 0 -1" diffuse="0.6 0.6 0.6" castshadow="false"/>
  <light name="side" pos="-0.3 -0.6 0.9" dir="0.5 0.6 -0.6" diffuse="0.3 0.3 0.3" castshadow="false"/>
  <geom name="table" type="plane" pos="0 0 {TABLE_Z_M}" size="1.5 1.5 0.05" material="table_mat"/>
{_room_xml()}
{_gripper_xml(cfg)}
{join("worldbody")}
</worldbody>
<equality>
  <weld name="{ARM_WELD}" body1="{MOCAP_BODY}" body2="{GRIPPER_BODY}" solref="{_v(cfg.weld_solref)}"
    solimp="0.9 0.95 0.001"/>
  <joint name="belt" joint1="{RIGHT_JOINT}" joint2="{LEFT_JOINT}" polycoef="0 1 0 0 0" solref="0.004 1"/>
{join("equality")}
</equality>
<tendon>
{join("tendon")}
</tendon>
<actuator>
  <position name="{GRIPPER_ACTUATOR}" joint="{LEFT_JOINT}" group="{GRIPPER_ACTUATOR_GROUP}"
    kp="{cfg.motor_kp_n_per_m:.6g}" kv="{cfg.motor_kv_ns_per_m:.6g}" ctrlrange="0 {stroke:.6g}"
    forcerange="{-cfg.motor_force_max_n:.6g} {cfg.motor_force_max_n:.6g}"/>
{join("actuator")}
</actuator>
<contact>
  <exclude body1="{LEFT_FINGER_BODY}" body2="{RIGHT_FINGER_BODY}"/>
{join("contact")}
</contact>
<sensor>
{join("sensor")}
</sensor>
<keyframe>
{join("keyframe")}
</keyframe>
</mujoco>
"""


def build_model(config: GripperModelConfig | None = None, fragments: Sequence[SceneFragment] = ()) -> mujoco.MjModel:
    """Compile the rig MJCF (plus ``fragments``) into an ``MjModel``; raises ValueError on bad MJCF."""
    xml = build_scene_xml(config, fragments)
    try:
        return mujoco.MjModel.from_xml_string(xml)
    except ValueError as err:
        names = ", ".join(f.name for f in fragments) or "none"
        raise ValueError(f"the rig MJCF did not compile (fragments: {names}): {err}") from err


def camera_intrinsics(fovy_deg: float, width_px: int, height_px: int) -> tuple[float, float, float, float]:
    """Pinhole (fx, fy, cx, cy) in pixels of a MuJoCo perspective camera rendered at width x height.

    MuJoCo keeps ``fovy`` vertical and square pixels; OpenCV pixel centres are at integer coordinates.
    """
    fy = (height_px / 2.0) / math.tan(math.radians(fovy_deg) / 2.0)
    return fy, fy, width_px / 2.0 - 0.5, height_px / 2.0 - 0.5
