"""The simulated arm's motion generator: the impedance set point (the mocap body) moves toward the
commanded end-effector target at bounded linear and angular speed, or holds where it is after a stop."""

from __future__ import annotations

import mujoco
import numpy as np
import numpy.typing as npt

from sim.pose_math import Mat4, mat_from_quat, quat_from_mat


def checked_pose(T_world_ee: npt.ArrayLike) -> Mat4:
    """``T_world_ee`` as a float 4x4; ValueError unless it is finite with an orthonormal rotation."""
    T = np.asarray(T_world_ee, dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise ValueError(f"T_world_ee must be a finite 4x4 matrix, got shape {T.shape}")
    R = T[:3, :3]
    if abs(np.linalg.det(R) - 1.0) > 1e-3 or not np.allclose(R @ R.T, np.eye(3), atol=1e-3):
        raise ValueError("T_world_ee rotation is not orthonormal")
    return T


class ArmMotion:
    """The target of mocap body ``mocap_id`` and the steps that bring its set point there (at most
    ``max_speed_mps`` and ``max_angular_speed_rps``)."""

    def __init__(self, mocap_id: int, home: Mat4, max_speed_mps: float, max_angular_speed_rps: float) -> None:
        self._mocap_id = mocap_id
        self._max_speed_mps = max_speed_mps
        self._max_angular_speed_rps = max_angular_speed_rps
        self._target_T = home.copy()
        self._target_quat = quat_from_mat(home[:3, :3])
        self._hold_requested = False
        self._at_target = True

    def reset(self, data: mujoco.MjData, home: Mat4) -> None:
        """Put the set point at ``home`` and make it the target."""
        q = quat_from_mat(home[:3, :3])
        data.mocap_pos[self._mocap_id] = home[:3, 3]
        data.mocap_quat[self._mocap_id] = q
        self._target_T = home.copy()
        self._target_quat = q.copy()
        self._at_target = True

    def set_target(self, T: Mat4) -> None:
        """Move toward ``T`` (a :func:`checked_pose`) from the next step on."""
        self._target_T = T.copy()
        self._target_quat = quat_from_mat(T[:3, :3])
        self._at_target = False

    def target(self) -> Mat4:
        """A copy of the commanded target."""
        return self._target_T.copy()

    def hold(self) -> None:
        """Stop the set point where it is at the next step (a flag: safe without the world lock)."""
        self._hold_requested = True

    def advance(self, data: mujoco.MjData, dt: float) -> bool:
        """Move the impedance set point (mocap) toward the target at bounded speed; True while moving."""
        d = data
        pos = d.mocap_pos[self._mocap_id]
        quat = d.mocap_quat[self._mocap_id]
        if self._hold_requested:
            # an emergency stop: the set point stops where it is (a held target, as franky's stop holds)
            self._hold_requested = False
            T = np.eye(4)
            T[:3, :3] = mat_from_quat(quat)
            T[:3, 3] = pos
            self._target_T, self._target_quat = T, quat.copy()
            self._at_target = True
        if self._at_target:
            return False
        dp = self._target_T[:3, 3] - pos
        q_t = self._target_quat
        rotvec = np.zeros(3)
        mujoco.mju_subQuat(rotvec, q_t, quat)
        dist, ang = float(np.linalg.norm(dp)), float(np.linalg.norm(rotvec))
        if dist < 1e-9 and ang < 1e-9:
            self._at_target = True
            return False
        max_d = self._max_speed_mps * dt
        max_a = self._max_angular_speed_rps * dt
        if dist > max_d:
            dp *= max_d / dist
        if ang > max_a:
            rotvec *= max_a / ang
        d.mocap_pos[self._mocap_id] = pos + dp
        if ang <= max_a:
            d.mocap_quat[self._mocap_id] = q_t
        else:
            q = quat.copy()
            mujoco.mju_quatIntegrate(q, rotvec, 1.0)
            d.mocap_quat[self._mocap_id] = q
        return True
