"""The simulated devices of the FARM rig: twins of the real drivers on a :class:`sim.world.SimWorld`.

Each device implements its ``farm_core.devices.interfaces`` class exactly. Its clock is the world's sim
clock; on ``connect()`` it registers a publisher with the world, which calls it whenever its period of sim
time has elapsed (camera 30 Hz, tactile 25 Hz, pose 120 Hz, gripper 50 Hz, arm 100 Hz by default), on the
thread that steps the world (``world.step_for`` in synchronous use, the real-time thread otherwise). So
``read()`` returns once the world has been stepped far enough, and ``read_latest(max_age_s)`` measures age
in sim time. Rendering happens inside those publishers, i.e. on the stepping thread.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from farm_core.calibration.width_map import WidthMap
from farm_core.devices.interfaces import Arm, Camera, Gripper, PoseTracker, TactileSensor
from farm_core.devices.samples import ArmState, CameraFrame, FloatArray, GripperState, PoseSample, TactileFrame
from farm_core.errors import ConfigurationError, SafetyError
from sim.contact import GelContact, TactileRenderer
from sim.step_hooks import HookHandle
from sim.world import SimWorld


class _Publishing:
    """What every simulated device shares: while connected, the world calls ``_on_tick`` at ``rate_hz``.

    A device sets ``world`` and ``_rate`` in its ``__init__``; connecting registers the publisher (and counts
    the device for the world's real-time autostart), disconnecting removes it.
    """

    name: str
    world: SimWorld
    _rate: float
    _handle: HookHandle | None = None
    _seq: int = 0

    @property
    def rate_hz(self) -> float:
        """Samples per second of sim time."""
        return self._rate

    def _connect(self) -> None:
        self._seq = 0
        self._handle = self.world.add_publisher(self._rate, self._on_tick, self.name)
        self.world.device_connected()

    def _disconnect(self) -> None:
        if self._handle is not None:
            self.world.remove_hook(self._handle)
            self._handle = None
            self.world.device_disconnected()

    def _next_seq(self) -> int:
        self._seq += 1
        return self._seq

    def _on_tick(self, t_ns: int) -> None:
        raise NotImplementedError


class SimCamera(_Publishing, Camera):
    """The wrist D405 twin: ``width`` x ``height`` RGB frames (native 848x480) at ``rate_hz``."""

    def __init__(self, name: str, world: SimWorld, width: int = 848, height: int = 480, rate_hz: float = 30.0) -> None:
        Camera.__init__(self, name, clock=world)
        if width < 1 or height < 1 or width > 848 or height > 480:
            raise ConfigurationError(f"camera size {width}x{height} must lie within 1x1 .. 848x480")
        self.world = world
        self._size = (int(width), int(height))
        self._rate = float(rate_hz)

    @property
    def resolution(self) -> tuple[int, int]:
        return self._size

    def intrinsics(self) -> tuple[float, float, float, float]:
        """(fx, fy, cx, cy) in pixels of the delivered frames."""
        return self.world.camera_intrinsics(*self._size)

    def _on_tick(self, t_ns: int) -> None:
        img = self.world.render_wrist(*self._size)
        self._publish(CameraFrame(t_ns=t_ns, image=img, seq=self._next_seq()))


class SimTactile(_Publishing, TactileSensor):
    """The GelSight Mini twin at ``rate_hz`` (25 Hz).

    Every frame carries the ground-truth grid (``grid_gt_n``); ``image`` comes from ``renderer`` (a
    :class:`sim.contact.TactileRenderer`, e.g. ``sim.tactile.render.default_renderer()``) or is None
    without one. ``last_contact`` keeps the latest :class:`GelContact`.
    """

    def __init__(
        self, name: str, world: SimWorld, renderer: TactileRenderer | None = None, rate_hz: float = 25.0
    ) -> None:
        TactileSensor.__init__(self, name, clock=world)
        self.world = world
        self.renderer = renderer
        self._rate = float(rate_hz)
        self.last_contact: GelContact | None = None

    def _on_tick(self, t_ns: int) -> None:
        contact = self.world.gel_contact()
        self.last_contact = contact
        image = self.renderer(contact) if self.renderer is not None else None
        self._publish(TactileFrame(t_ns=t_ns, image=image, seq=self._next_seq(), grid_gt_n=contact.grid_n))


def pose_from_xyz_rpy(xyz_rpy: npt.ArrayLike) -> npt.NDArray[np.float64]:
    """4x4 pose from (x, y, z) in m and (roll, pitch, yaw) in rad, R = Rz(yaw) Ry(pitch) Rx(roll)."""
    x, y, z, roll, pitch, yaw = (float(v) for v in np.asarray(xyz_rpy, dtype=np.float64).reshape(6))
    cr, sr, cp, sp, cy, sy = np.cos(roll), np.sin(roll), np.cos(pitch), np.sin(pitch), np.cos(yaw), np.sin(yaw)
    T = np.eye(4)
    T[:3, :3] = np.array(
        [
            [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr],
        ]
    )
    T[:3, 3] = (x, y, z)
    return T


class SimPose(_Publishing, PoseTracker):
    """The OptiTrack twin: pose of the gripper's rigid body in the tracker frame, at ``rate_hz``.

    The sample is ``T_tracker_world @ T_world_ee @ T_ee_body`` (both default to identity: the tracker
    frame is the robot base and the rigid body is the TCP frame); set them to give hand-eye calibration
    something to find. ``noise_std_m`` adds Gaussian position noise from its own seeded generator.
    """

    def __init__(
        self,
        name: str,
        world: SimWorld,
        rate_hz: float = 120.0,
        noise_std_m: float = 0.0,
        seed: int = 0,
        T_tracker_world: npt.ArrayLike | None = None,
        T_ee_body: npt.ArrayLike | None = None,
    ) -> None:
        PoseTracker.__init__(self, name, clock=world)
        self.world = world
        self._rate = float(rate_hz)
        self._noise = float(noise_std_m)
        self.T_tracker_world = np.eye(4) if T_tracker_world is None else np.asarray(T_tracker_world, dtype=float)
        self.T_ee_body = np.eye(4) if T_ee_body is None else np.asarray(T_ee_body, dtype=float)
        self._rng = np.random.default_rng(seed)

    def _on_tick(self, t_ns: int) -> None:
        T = self.T_tracker_world @ self.world.ee_pose() @ self.T_ee_body
        pos = T[:3, 3].copy()
        if self._noise > 0:
            pos += self._rng.normal(0.0, self._noise, 3)
        self._publish(PoseSample(t_ns=t_ns, position_m=pos, rotation=T[:3, :3].copy(), seq=self._next_seq()))


class SimGripper(_Publishing, Gripper):
    """The XL430 twin at motor level; ``width_map`` defaults to the mechanism's exact map."""

    def __init__(self, name: str, world: SimWorld, width_map: WidthMap | None = None, rate_hz: float = 50.0) -> None:
        Gripper.__init__(self, name, width_map or world.true_width_map, clock=world)
        self.world = world
        self._rate = float(rate_hz)

    def set_torque(self, enabled: bool) -> None:
        self.require_connected()
        self.world.set_gripper_torque(enabled)

    def set_goal_position(self, ticks: int) -> None:
        self.require_connected()
        self.world.set_gripper_goal_ticks(ticks)

    def present_position(self) -> int:
        self.require_connected()
        return self.world.gripper_present_ticks()

    def present_load(self) -> float:
        self.require_connected()
        return self.world.gripper_load()

    def _on_tick(self, t_ns: int) -> None:
        ticks = self.world.gripper_present_ticks()
        self._publish(
            GripperState(
                t_ns=t_ns,
                present_position_ticks=ticks,
                goal_position_ticks=self.world.gripper_goal_ticks(),
                present_load=self.world.gripper_load(),
                width_m=self.width_map.width_m(ticks),
                torque_enabled=self.world.gripper_torque_enabled,
                seq=self._next_seq(),
            )
        )


@dataclass(frozen=True)
class ArmLimits:
    """Safety limits of the simulated arm: a reflex when the external force exceeds ``max_force_n``;
    targets outside the box ``workspace_min_m`` .. ``workspace_max_m`` (world frame) are refused."""

    max_force_n: float = 80.0
    workspace_min_m: tuple[float, float, float] = (0.1, -0.6, -0.05)
    workspace_max_m: tuple[float, float, float] = (0.9, 0.6, 0.8)


class SimArm(_Publishing, Arm):
    """The Franka (Cartesian impedance) twin: the world's mocap + soft weld, states at ``rate_hz``.

    Like a Franka reflex, an external force above ``limits.max_force_n`` puts the arm in an error state:
    it holds its pose and refuses targets until :meth:`recover`.
    """

    def __init__(self, name: str, world: SimWorld, rate_hz: float = 100.0, limits: ArmLimits | None = None) -> None:
        Arm.__init__(self, name, clock=world)
        self.world = world
        self.limits = limits or ArmLimits()
        self._rate = float(rate_hz)
        self._error: str | None = None

    def _connect(self) -> None:
        self._error = None
        super()._connect()

    def send_target(self, T_base_ee: FloatArray) -> None:
        self.require_connected()
        if self._error is not None:
            raise SafetyError(f"arm '{self.name}' is in error ({self._error}): call recover() first")
        T = np.asarray(T_base_ee, dtype=np.float64)
        if T.shape != (4, 4):
            raise SafetyError(f"arm '{self.name}': target must be a 4x4 pose, got shape {T.shape}")
        lo, hi = np.asarray(self.limits.workspace_min_m), np.asarray(self.limits.workspace_max_m)
        p = T[:3, 3]
        if np.any(p < lo) or np.any(p > hi):
            raise SafetyError(
                f"arm '{self.name}': target position {np.round(p, 3).tolist()} m is outside the workspace "
                f"{lo.tolist()} .. {hi.tolist()}; send a target inside it"
            )
        try:
            self.world.set_ee_target(T)
        except ValueError as err:
            raise SafetyError(f"arm '{self.name}': invalid target: {err}") from err

    def current_pose(self) -> FloatArray:
        self.require_connected()
        return self.world.ee_pose()

    def stop(self) -> None:
        self.require_connected()
        self.world.set_ee_target(self.world.ee_pose())

    @property
    def error(self) -> str | None:
        return self._error

    def recover(self) -> None:
        self.require_connected()
        self.world.set_ee_target(self.world.ee_pose())
        self._error = None

    def _check_reflex(self, wrench: npt.NDArray[np.float64]) -> None:
        f = float(np.linalg.norm(wrench[:3]))
        if self._error is None and f > self.limits.max_force_n:
            self._error = (
                f"cartesian reflex: external force {f:.1f} N exceeds {self.limits.max_force_n:.1f} N; "
                "move away from the contact after recover()"
            )
            self.world.set_ee_target(self.world.ee_pose())

    def _on_tick(self, t_ns: int) -> None:
        wrench = self.world.ee_wrench()
        self._check_reflex(wrench)
        self._publish(
            ArmState(
                t_ns=t_ns, T_base_ee=self.world.ee_pose(), wrench_ee=wrench, error=self._error, seq=self._next_seq()
            )
        )
