"""4x4 poses and wxyz quaternions from MuJoCo's positions and rotation matrices."""

from __future__ import annotations

import mujoco
import numpy as np
import numpy.typing as npt

Mat4 = npt.NDArray[np.float64]


def mat4(pos: npt.ArrayLike, rot: npt.ArrayLike) -> Mat4:
    """The 4x4 pose of a position (3,) and a rotation matrix (3x3 or its 9 entries)."""
    T = np.eye(4)
    T[:3, :3] = np.asarray(rot, dtype=np.float64).reshape(3, 3)
    T[:3, 3] = np.asarray(pos, dtype=np.float64).reshape(3)
    return T


def mat_from_quat(quat: npt.ArrayLike) -> npt.NDArray[np.float64]:
    """3x3 rotation matrix of a wxyz quaternion."""
    R = np.zeros(9)
    mujoco.mju_quat2Mat(R, np.asarray(quat, dtype=np.float64))
    return R.reshape(3, 3)


def quat_from_mat(R: npt.ArrayLike) -> npt.NDArray[np.float64]:
    """The wxyz quaternion of a 3x3 rotation matrix."""
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, np.asarray(R, dtype=np.float64).reshape(9))
    return q
