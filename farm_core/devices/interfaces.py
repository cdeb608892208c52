"""The five device interfaces. Real drivers (this package) and simulated twins (``sim``) implement them.

All poses are in SI units; ``T_a_b`` is the 4x4 pose of frame b in frame a.
"""

from __future__ import annotations

from abc import abstractmethod
from typing import TYPE_CHECKING

from farm_core.calibration.width_map import WidthMap
from farm_core.clock import Clock
from farm_core.devices.base import Device
from farm_core.devices.samples import ArmState, CameraFrame, FloatArray, GripperState, PoseSample, TactileFrame

if TYPE_CHECKING:
    from farm_core.force.marker_reference import MarkerReference


class Camera(Device[CameraFrame]):
    """An RGB camera (wrist RealSense D405: 848x480 at 30 Hz)."""

    kind = "camera"

    @property
    @abstractmethod
    def resolution(self) -> tuple[int, int]:
        """(width, height) of delivered frames in pixels."""

    @property
    @abstractmethod
    def rate_hz(self) -> float:
        """Nominal frame rate."""


class TactileSensor(Device[TactileFrame]):
    """A vision-based tactile sensor (GelSight Mini: 320x240 RGB at 25 Hz, the reference clock)."""

    kind = "tactile"

    @property
    @abstractmethod
    def rate_hz(self) -> float:
        """Nominal frame rate."""

    @property
    def marker_reference(self) -> MarkerReference | None:
        """This sensor's own no-contact marker pattern for the marker shear, when it has one (None: the
        estimator's shipped reference, which is the simulated sensor's)."""
        return None


class PoseTracker(Device[PoseSample]):
    """A motion-capture rigid body (OptiTrack, ~120 Hz), in the tracker's world frame."""

    kind = "pose"

    @property
    @abstractmethod
    def rate_hz(self) -> float:
        """Nominal sample rate."""


class Gripper(Device[GripperState]):
    """The Actuated UMI gripper at motor level (one DYNAMIXEL XL430), with width through a WidthMap.

    States are published at the motor's polling rate (~50 Hz).
    """

    kind = "gripper"

    def __init__(self, name: str, width_map: WidthMap, clock: Clock | None = None) -> None:
        super().__init__(name, clock)
        self.width_map = width_map

    @abstractmethod
    def set_torque(self, enabled: bool) -> None:
        """Enable or disable motor torque (disabled: the springs open the fingers)."""

    @abstractmethod
    def set_goal_position(self, ticks: int) -> None:
        """Command the motor's internal position controller to ``ticks``."""

    @abstractmethod
    def present_position(self) -> int:
        """Current motor position in ticks (a fresh read)."""

    @abstractmethod
    def present_load(self) -> float:
        """Current motor load (XL430 units of 0.1 % max torque, positive closing)."""

    def set_width(self, width_m: float) -> int:
        """Command a finger gap in metres; returns the goal in ticks."""
        ticks = self.width_map.ticks(width_m)
        self.set_goal_position(ticks)
        return ticks

    def width(self) -> float:
        """Current finger gap in metres, from the present position."""
        return self.width_map.width_m(self.present_position())


class Arm(Device[ArmState]):
    """A Cartesian-controlled arm (Franka via franky: Cartesian impedance tracking of streamed targets)."""

    kind = "arm"

    @abstractmethod
    def send_target(self, T_base_ee: FloatArray) -> None:
        """Stream a new absolute end-effector target (4x4, base frame); replaces the previous one."""

    @abstractmethod
    def current_pose(self) -> FloatArray:
        """Current end-effector pose 4x4 in the base frame (a fresh read)."""

    @abstractmethod
    def stop(self) -> None:
        """Stop motion now and hold the current pose."""

    def emergency_stop(self) -> None:
        """Stop motion now and refuse targets until :meth:`recover` (the e-stop: a target that a thread
        still sends after it must not start the arm again). The default stops; a driver that would
        restart on the next target latches."""
        self.stop()

    @property
    @abstractmethod
    def error(self) -> str | None:
        """The arm's error/reflex message, or None when it can move."""

    @abstractmethod
    def recover(self) -> None:
        """Clear a recoverable error so that targets are accepted again."""
