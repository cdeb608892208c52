"""Timestamped samples produced by devices.

Images are HxWx3 uint8 RGB. Every sample has ``t_ns``, monotonic capture time in nanoseconds from the
device's clock (host ``time.monotonic_ns()`` on real hardware, the simulation clock in simulation).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]
ImageU8 = npt.NDArray[np.uint8]


@dataclass(frozen=True, slots=True)
class CameraFrame:
    """One wrist-camera frame: ``image`` HxWx3 uint8 RGB."""

    t_ns: int
    image: ImageU8
    seq: int = 0


@dataclass(frozen=True, slots=True)
class TactileFrame:
    """One GelSight Mini frame.

    ``image``: 240x320x3 uint8 RGB (already the FEATS 320x240 crop) or a raw sensor frame; ``None`` only
    for a simulated pad before the tactile renderer is attached.
    ``grid_gt_n``: optional ground-truth force distribution 3x24x32 (shear x, shear y, normal z; N per
    cell; normal negative when pressing), available in simulation for evaluation only.
    """

    t_ns: int
    image: ImageU8 | None
    seq: int = 0
    grid_gt_n: FloatArray | None = None


@dataclass(frozen=True, slots=True)
class PoseSample:
    """Pose of a tracked rigid body in the tracker frame.

    ``position_m`` (3,), ``rotation`` 3x3 rotation matrix (tracker <- body), ``tracked`` False when the
    tracker lost the body (position and rotation then repeat the last good values).
    """

    t_ns: int
    position_m: FloatArray
    rotation: FloatArray
    tracked: bool = True
    seq: int = 0


@dataclass(frozen=True, slots=True)
class GripperState:
    """Motor-level gripper state.

    ``present_position_ticks`` and ``goal_position_ticks`` in motor ticks; ``present_load`` in the motor's
    signed load units (XL430: 0.1 % of max torque, positive when closing); ``width_m`` is the finger gap
    derived through the width<->ticks calibration; ``torque_enabled`` mirrors the motor's torque state.
    """

    t_ns: int
    present_position_ticks: int
    goal_position_ticks: int
    present_load: float
    width_m: float
    torque_enabled: bool
    seq: int = 0


@dataclass(frozen=True, slots=True)
class ArmState:
    """Cartesian arm state: ``T_base_ee`` 4x4 homogeneous pose of the end effector in the robot base.

    ``wrench_ee`` (6,) estimated external force (N) and torque (N m) at the end effector, in the base
    frame; ``error`` a human-readable error when the arm is in a reflex/error state, else ``None``.
    """

    t_ns: int
    T_base_ee: FloatArray
    wrench_ee: FloatArray = field(default_factory=lambda: np.zeros(6))
    error: str | None = None
    seq: int = 0
