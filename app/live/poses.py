"""Pose conversions between the rig's 4x4 matrices and viser's (wxyz quaternion, position) pairs."""

from __future__ import annotations

import mujoco
import numpy as np
import numpy.typing as npt


def T_to_wxyz_pos(T: npt.NDArray[np.float64]) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    """(wxyz unit quaternion, position m) of a 4x4 pose."""
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, np.ascontiguousarray(T[:3, :3], dtype=np.float64).reshape(9))
    return q, np.array(T[:3, 3], dtype=np.float64)


def wxyz_pos_to_T(wxyz: npt.ArrayLike, pos: npt.ArrayLike) -> npt.NDArray[np.float64]:
    """4x4 pose of a (wxyz quaternion, position m) pair; the quaternion is normalised first."""
    q = np.asarray(wxyz, dtype=np.float64)
    q = q / max(float(np.linalg.norm(q)), 1e-12)
    R = np.zeros(9)
    mujoco.mju_quat2Mat(R, q)
    T = np.eye(4)
    T[:3, :3] = R.reshape(3, 3)
    T[:3, 3] = np.asarray(pos, dtype=np.float64)
    return T
