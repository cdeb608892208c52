"""Settings of the simulated world (:class:`sim.world.SimWorld`)."""

from __future__ import annotations

from dataclasses import dataclass, field

from farm_core.errors import ConfigurationError
from sim.gel_model import GelModelConfig
from sim.gripper_motor import XL430_PROFILE_VELOCITY_TICKS_S
from sim.models.umi import GripperModelConfig


def _home_pose() -> tuple[tuple[float, ...], ...]:
    return ((0.0, 1.0, 0.0, 0.45), (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, -1.0, 0.25), (0.0, 0.0, 0.0, 1.0))


@dataclass(frozen=True)
class WorldConfig:
    """Settings of the simulated world.

    ``home_ee_pose``: gripper pose after reset (default 0.45 m in front of the base, 0.25 m above the
    table, fingers pointing down). ``arm_max_speed_mps`` / ``arm_max_angular_speed_rps`` limit how fast the
    impedance set point follows a target (the arm's motion generator). ``gel_depth_shape``: resolution of
    the gel depth render (a multiple of 24x32). ``gel``: the elastic gel model that turns MuJoCo's pad contact
    into indentation, shear displacement and the ground-truth grid (:mod:`sim.gel_model`).
    ``gripper_profile_velocity_ticks_s``: the XL430's Profile Velocity in ticks/s: the actuator's set point
    moves toward a new goal position at most this fast, as the motor's profile generator does; 0 means no
    profile (the set point jumps to the goal and only the actuator's own dynamics limit the speed).
    """

    model: GripperModelConfig = field(default_factory=GripperModelConfig)
    seed: int = 0
    ticks_max: int = 4095
    home_ee_pose: tuple[tuple[float, ...], ...] = field(default_factory=_home_pose)
    arm_max_speed_mps: float = 0.5
    arm_max_angular_speed_rps: float = 2.5
    gel_depth_shape: tuple[int, int] = (48, 64)
    gel: GelModelConfig = field(default_factory=GelModelConfig)
    realtime_max_lag_s: float = 0.25
    gripper_profile_velocity_ticks_s: float = XL430_PROFILE_VELOCITY_TICKS_S

    def __post_init__(self) -> None:
        v = self.gripper_profile_velocity_ticks_s
        if not v >= 0.0:
            raise ConfigurationError(f"WorldConfig.gripper_profile_velocity_ticks_s must be >= 0 (0: none), got {v}")
