"""Rotation and pose conversions between 4x4 poses and the policy's 9-D pose vector.

The 6D rotation representation (Zhou et al., 2019) is the first two columns of the rotation matrix,
ordered column-major as in :data:`farm_core.datasets.schema.POSE_NAMES`: ``(r00, r10, r20, r01, r11, r21)``.
Going back, Gram-Schmidt orthonormalises the two columns and the third is their cross product, so any
6-vector with two non-parallel halves maps to a proper rotation (det = +1).
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from farm_core.errors import DataError

FloatArray = npt.NDArray[np.float64]

#: below this norm a 6D half (or its orthogonal residual) is treated as degenerate
DEGENERATE_NORM = 1e-9


def rot6d_from_matrix(R: npt.ArrayLike) -> FloatArray:
    """(..., 3, 3) rotation matrices -> (..., 6) first two columns, column-major ``(r00, r10, r20, r01, r11, r21)``."""
    m = np.asarray(R, dtype=np.float64)
    if m.shape[-2:] != (3, 3):
        raise DataError(f"rot6d_from_matrix needs (..., 3, 3) matrices, got shape {m.shape}")
    return np.concatenate([m[..., :, 0], m[..., :, 1]], axis=-1)


def matrix_from_rot6d(r6: npt.ArrayLike) -> FloatArray:
    """(..., 6) 6D rotations -> (..., 3, 3) proper rotation matrices by Gram-Schmidt.

    Raises :class:`DataError` when a column is (near) zero or the two columns are parallel; the policy
    output is then not a rotation and must not be executed.
    """
    v = np.asarray(r6, dtype=np.float64)
    if v.shape[-1] != 6:
        raise DataError(f"matrix_from_rot6d needs (..., 6) vectors, got shape {v.shape}")
    a1 = v[..., 0:3]
    a2 = v[..., 3:6]
    n1 = np.linalg.norm(a1, axis=-1, keepdims=True)
    if np.any(n1 < DEGENERATE_NORM):
        raise DataError("6D rotation has a zero first column: the action is not a rotation")
    b1 = a1 / n1
    u2 = a2 - np.sum(b1 * a2, axis=-1, keepdims=True) * b1
    n2 = np.linalg.norm(u2, axis=-1, keepdims=True)
    if np.any(n2 < DEGENERATE_NORM):
        raise DataError("6D rotation has parallel columns: the action is not a rotation")
    b2 = u2 / n2
    b3 = np.cross(b1, b2)
    return np.stack([b1, b2, b3], axis=-1)


def pose9_from_matrix(T: npt.ArrayLike) -> FloatArray:
    """4x4 homogeneous pose -> (9,) ``(x, y, z, r00, r10, r20, r01, r11, r21)`` (m, unitless)."""
    m = np.asarray(T, dtype=np.float64)
    if m.shape != (4, 4):
        raise DataError(f"pose9_from_matrix needs a 4x4 pose, got shape {m.shape}")
    return np.concatenate([m[:3, 3], rot6d_from_matrix(m[:3, :3])])


def matrix_from_pose9(p: npt.ArrayLike) -> FloatArray:
    """(9,) ``(x, y, z, 6D rotation)`` -> 4x4 homogeneous pose (rotation orthonormalised)."""
    v = np.asarray(p, dtype=np.float64)
    if v.shape != (9,):
        raise DataError(f"matrix_from_pose9 needs a (9,) vector, got shape {v.shape}")
    T = np.eye(4)
    T[:3, :3] = matrix_from_rot6d(v[3:9])
    T[:3, 3] = v[:3]
    return T


def rotation_angle(R: npt.ArrayLike) -> float:
    """Angle (rad, in [0, pi]) of the rotation matrix ``R``."""
    m = np.asarray(R, dtype=np.float64)
    c = (np.trace(m) - 1.0) / 2.0
    return float(np.arccos(np.clip(c, -1.0, 1.0)))


def axis_angle_from_matrix(R: npt.ArrayLike) -> FloatArray:
    """Rotation vector (3,) = axis * angle (rad) of ``R``; robust near 0 and pi."""
    m = np.asarray(R, dtype=np.float64)
    angle = rotation_angle(m)
    if angle < 1e-9:
        return np.zeros(3)
    if np.pi - angle < 1e-6:
        # near pi: axis from the largest diagonal entry of (R + I) / 2
        B = (m + np.eye(3)) / 2.0
        i = int(np.argmax(np.diag(B)))
        axis = B[:, i] / np.sqrt(max(B[i, i], 1e-12))
        return np.asarray(axis / np.linalg.norm(axis) * angle, dtype=np.float64)
    w = np.array([m[2, 1] - m[1, 2], m[0, 2] - m[2, 0], m[1, 0] - m[0, 1]]) / (2.0 * np.sin(angle))
    return np.asarray(w * angle, dtype=np.float64)


def matrix_from_axis_angle(rotvec: npt.ArrayLike) -> FloatArray:
    """Rotation matrix of a rotation vector (3,) = axis * angle (rad), by Rodrigues' formula."""
    w = np.asarray(rotvec, dtype=np.float64).reshape(3)
    angle = float(np.linalg.norm(w))
    if angle < 1e-12:
        return np.eye(3)
    k = w / angle
    K = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.asarray(np.eye(3) + np.sin(angle) * K + (1.0 - np.cos(angle)) * (K @ K), dtype=np.float64)
