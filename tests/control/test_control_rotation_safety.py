"""6D rotation conversions and the safety limits."""

from __future__ import annotations

import numpy as np
import pytest

from farm_core.control.rotation import (
    axis_angle_from_matrix,
    matrix_from_axis_angle,
    matrix_from_pose9,
    matrix_from_rot6d,
    pose9_from_matrix,
    rot6d_from_matrix,
    rotation_angle,
)
from farm_core.control.safety import SafetyConfig, SafetyLimits
from farm_core.datasets.schema import POSE_NAMES
from farm_core.errors import ConfigurationError, DataError, SafetyError


def _random_rotations(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    q = rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    w, x, y, z = q.T
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
            np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
            np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
        ],
        axis=1,
    )


def test_6d_is_the_first_two_columns_in_schema_order() -> None:
    R = _random_rotations(1)[0]
    r6 = rot6d_from_matrix(R)
    names = POSE_NAMES[3:]
    for k, name in enumerate(names):
        i, j = int(name[1]), int(name[2])
        assert r6[k] == R[i, j]


def test_6d_round_trip_and_gram_schmidt() -> None:
    Rs = _random_rotations(200)
    back = matrix_from_rot6d(rot6d_from_matrix(Rs))
    np.testing.assert_allclose(back, Rs, atol=1e-12)
    # a perturbed, scaled 6D vector still maps to a proper rotation whose first column keeps its direction
    rng = np.random.default_rng(1)
    r6 = rot6d_from_matrix(Rs) * 3.0 + rng.normal(scale=0.05, size=(200, 6))
    M = matrix_from_rot6d(r6)
    np.testing.assert_allclose(M @ np.swapaxes(M, -1, -2), np.broadcast_to(np.eye(3), M.shape), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(M), 1.0, atol=1e-12)
    np.testing.assert_allclose(M[..., :, 0], r6[:, :3] / np.linalg.norm(r6[:, :3], axis=1, keepdims=True))


def test_pose9_round_trip() -> None:
    T = np.eye(4)
    T[:3, :3] = _random_rotations(1, 3)[0]
    T[:3, 3] = (0.4, -0.1, 0.25)
    p = pose9_from_matrix(T)
    assert p.shape == (9,)
    np.testing.assert_allclose(matrix_from_pose9(p), T, atol=1e-12)


def test_degenerate_6d_is_rejected() -> None:
    with pytest.raises(DataError):
        matrix_from_rot6d(np.array([0.0, 0, 0, 0, 1, 0]))
    with pytest.raises(DataError):
        matrix_from_rot6d(np.array([1.0, 0, 0, 2, 0, 0]))


def test_axis_angle_round_trip_including_pi() -> None:
    for rv in ([0.0, 0.0, 0.0], [0.3, -0.2, 0.1], [np.pi, 0.0, 0.0], [0.0, np.pi / np.sqrt(2), np.pi / np.sqrt(2)]):
        R = matrix_from_axis_angle(rv)
        back = matrix_from_axis_angle(axis_angle_from_matrix(R))
        np.testing.assert_allclose(back, R, atol=1e-6)
        assert rotation_angle(R) == pytest.approx(np.linalg.norm(rv), abs=1e-6)


def test_workspace_and_speed_clamps() -> None:
    lim = SafetyLimits(SafetyConfig(max_linear_speed_m_s=0.2, max_angular_speed_rad_s=1.0))
    prev = np.eye(4)
    prev[:3, 3] = (0.5, 0.0, 0.3)
    far = prev.copy()
    far[:3, 3] = (2.0, 0.0, 0.3)  # outside the box and far away
    T, rep = lim.clamp_target(far, prev, 0.1)
    assert rep.workspace_clamped and rep.linear_speed_clamped
    assert np.linalg.norm(T[:3, 3] - prev[:3, 3]) == pytest.approx(0.02)
    T2, rep2 = lim.clamp_target(far, None, 0.1)
    assert T2[0, 3] == pytest.approx(0.8) and not rep2.linear_speed_clamped
    rot = prev.copy()
    rot[:3, :3] = matrix_from_axis_angle([0.0, 0.0, 1.0])
    T3, rep3 = lim.clamp_target(rot, prev, 0.1)
    assert rep3.angular_speed_clamped
    assert rotation_angle(T3[:3, :3] @ prev[:3, :3].T) == pytest.approx(0.1)
    np.testing.assert_allclose(axis_angle_from_matrix(T3[:3, :3]), [0.0, 0.0, 0.1], atol=1e-9)
    assert lim.clamps == 3
    _, rep4 = lim.clamp_target(prev, prev, 0.1)
    assert not (rep4.workspace_clamped or rep4.linear_speed_clamped or rep4.angular_speed_clamped)


def test_wrench_threshold_raises_safety_error() -> None:
    lim = SafetyLimits(SafetyConfig(max_force_n=20.0, max_torque_nm=2.0))
    lim.check_wrench([10.0, 10.0, 10.0, 1.0, 1.0, 1.0])
    with pytest.raises(SafetyError, match="force"):
        lim.check_wrench([15.0, 15.0, 0.0, 0.0, 0.0, 0.0])
    with pytest.raises(SafetyError, match="torque"):
        lim.check_wrench([0.0, 0.0, 0.0, 0.0, 0.0, 2.5])
    with pytest.raises(SafetyError):
        lim.check_arm_error("cartesian_reflex")
    with pytest.raises(ConfigurationError):
        SafetyConfig(workspace_min_m=(1.0, 0.0, 0.0), workspace_max_m=(0.5, 1.0, 1.0))
