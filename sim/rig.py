"""``build_sim_rig``: the simulated FARM rig from the ``[sim]`` table of a rig file (or the built-in ``sim``).

Settings (all optional; unknown fields fail naming the field)::

    [sim]
    seed = 0              # world seed (reset hooks draw from world.rng)
    timestep = 0.002      # physics step, s
    realtime = false      # start the real-time thread on connect (server, recorder); else step_for()
    realtime_rate = 1.0   # sim seconds per wall second in real-time mode
    camera_width = 848    # wrist camera delivered size (rendered at the D405 aspect, then resized)
    camera_height = 480
    camera_rate_hz = 30.0
    tactile_rate_hz = 25.0
    pose_rate_hz = 120.0
    gripper_rate_hz = 50.0
    gripper_profile_velocity_ticks_s = 8376.14  # XL430 Profile Velocity (ticks/s; 0: none), see WorldConfig
    arm_rate_hz = 100.0
    tactile_renderer = true   # use sim.tactile.render.default_renderer() when that module exists
    pose_noise_std_m = 0.0
    tracker_in_base_xyz_rpy = [0, 0, 0, 0, 0, 0]     # T_base_tracker (m, rad); the pose device reports
    rigid_body_in_ee_xyz_rpy = [0, 0, 0, 0, 0, 0]    #   T_tracker_base @ T_base_ee @ T_ee_body
    arm_max_force_n = 80.0

The rig is a :class:`SimRig`: its world is ``rig.world`` (:func:`sim_world` gives it for any :class:`Rig`,
refusing one that is not simulated); it is the rig's emergency stop (``rig.estop``) and, through
:class:`sim.scene_poses.SimScenePoses`, its scene-pose source (``rig.scene``). With ``realtime = true``
connecting the first device starts the world's real-time thread and disconnecting the last one stops it.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from farm_core.errors import ConfigurationError
from farm_core.rig.config import format_validation_error
from farm_core.rig.rig import Rig
from sim.contact import TactileRenderer
from sim.devices import ArmLimits, SimArm, SimCamera, SimGripper, SimPose, SimTactile, pose_from_xyz_rpy
from sim.gripper_motor import XL430_PROFILE_VELOCITY_TICKS_S
from sim.models.umi import GripperModelConfig
from sim.scene_poses import SimScenePoses
from sim.world import SimWorld
from sim.world_config import WorldConfig

log = logging.getLogger(__name__)


class SimRigSettings(BaseModel):
    """Validated ``[sim]`` settings (see the module docstring)."""

    model_config = ConfigDict(extra="forbid")

    seed: int = 0
    timestep: float = Field(0.002, gt=0.0, le=0.01)
    realtime: bool = False
    realtime_rate: float = Field(1.0, gt=0.0, le=100.0)
    camera_width: int = Field(848, ge=1, le=848)
    camera_height: int = Field(480, ge=1, le=480)
    camera_rate_hz: float = Field(30.0, gt=0.0, le=200.0)
    tactile_rate_hz: float = Field(25.0, gt=0.0, le=200.0)
    pose_rate_hz: float = Field(120.0, gt=0.0, le=1000.0)
    gripper_rate_hz: float = Field(50.0, gt=0.0, le=500.0)
    gripper_profile_velocity_ticks_s: float = Field(XL430_PROFILE_VELOCITY_TICKS_S, ge=0.0, le=1e6)
    arm_rate_hz: float = Field(100.0, gt=0.0, le=1000.0)
    tactile_renderer: bool = True
    pose_noise_std_m: float = Field(0.0, ge=0.0, le=0.01)
    tracker_in_base_xyz_rpy: tuple[float, float, float, float, float, float] = (0.0,) * 6
    rigid_body_in_ee_xyz_rpy: tuple[float, float, float, float, float, float] = (0.0,) * 6
    arm_max_force_n: float = Field(80.0, gt=0.0)

    def world_config(self) -> WorldConfig:
        """The :class:`WorldConfig` these settings describe (seed, timestep, gripper profile velocity), e.g. for
        ``EnvConfig(world=...)`` so a task environment runs the rig file's world."""
        return WorldConfig(
            model=replace(GripperModelConfig(), timestep_s=self.timestep),
            seed=self.seed,
            gripper_profile_velocity_ticks_s=self.gripper_profile_velocity_ticks_s,
        )


@dataclass(kw_only=True)
class SimRig(Rig):
    """A :class:`Rig` on a simulated world: ``world`` (the :class:`SimWorld` its devices read and command)
    and ``settings`` (the ``[sim]`` table it was built from)."""

    world: SimWorld
    settings: SimRigSettings


def sim_world(rig: Rig) -> SimWorld:
    """The :class:`SimWorld` of a simulated rig; ConfigurationError for any other rig."""
    if isinstance(rig, SimRig):
        return rig.world
    raise ConfigurationError(
        f"rig '{rig.name}' is not a simulated rig (a {type(rig).__name__}, not a SimRig): it has no SimWorld"
    )


def default_tactile_renderer() -> TactileRenderer | None:
    """The simulated GelSight Mini renderer (:func:`sim.tactile.render.default_renderer`). Typed optional
    for the callers, which treat a rig without one as producing frames without an image."""
    from sim.tactile.render import default_renderer

    return default_renderer()


def parse_sim_settings(settings: dict[str, Any], name: str = "sim") -> SimRigSettings:
    """Validate ``settings``; ConfigurationError names each bad field as ``sim.FIELD``."""
    try:
        return SimRigSettings.model_validate(settings)
    except ValidationError as err:
        raise ConfigurationError(f"rig '{name}': {format_validation_error('sim.', err)}") from err


def build_sim_rig(name: str, settings: dict[str, Any]) -> SimRig:
    """Build (not connect) the simulated rig; ``rig.world`` is its :class:`SimWorld`."""
    s = parse_sim_settings(settings, name)
    world = SimWorld(s.world_config())
    renderer = default_tactile_renderer() if s.tactile_renderer else None
    rig = SimRig(
        name=name,
        clock=world,
        camera=SimCamera(f"{name}.camera", world, s.camera_width, s.camera_height, s.camera_rate_hz),
        tactile=SimTactile(f"{name}.tactile", world, renderer=renderer, rate_hz=s.tactile_rate_hz),
        pose=SimPose(
            f"{name}.pose",
            world,
            rate_hz=s.pose_rate_hz,
            noise_std_m=s.pose_noise_std_m,
            seed=s.seed,
            T_tracker_world=np.linalg.inv(pose_from_xyz_rpy(s.tracker_in_base_xyz_rpy)),
            T_ee_body=pose_from_xyz_rpy(s.rigid_body_in_ee_xyz_rpy),
        ),
        gripper=SimGripper(f"{name}.gripper", world, rate_hz=s.gripper_rate_hz),
        arm=SimArm(f"{name}.arm", world, rate_hz=s.arm_rate_hz, limits=ArmLimits(max_force_n=s.arm_max_force_n)),
        is_sim=True,
        estop=world,
        scene=SimScenePoses(world),
        world=world,
        settings=s,
    )
    if s.realtime:
        world.set_realtime_autostart(s.realtime_rate)
    return rig
