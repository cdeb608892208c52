"""Hand-eye calibration from the OptiTrack frame to the robot base (OpenCV, Tsai's method).

The tracked rigid body is mounted on the gripper. For pose pairs i (arm pose ``T_base_ee_i`` from the
robot, body pose ``T_tracker_body_i`` from OptiTrack) the unknowns satisfy

    T_base_ee_i @ T_ee_body = T_base_tracker @ T_tracker_body_i

This is the eye-to-hand configuration of ``cv2.calibrateHandEye``: the "camera" (the tracker) is fixed in
the world and the "target" (the rigid body) rides on the gripper. Passing the inverted arm poses
(base -> gripper) with the body poses (target -> camera) makes OpenCV return camera -> base, i.e.
``T_base_tracker``; ``T_ee_body`` follows as the rotation-averaged mean of
``inv(T_base_ee_i) @ T_base_tracker @ T_tracker_body_i``. The result is checked: enough poses with enough
rotation between them (Tsai needs at least two distinct rotation axes), and consistent residuals.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt

from farm_core.errors import CalibrationError

Mat4 = npt.NDArray[np.float64]


@dataclass(frozen=True)
class HandEyeConfig:
    """Thresholds: pose count, minimum rotation spread (deg), residual limits (m, deg)."""

    min_poses: int = 5
    min_rotation_spread_deg: float = 15.0
    min_axis_spread_deg: float = 10.0
    max_position_residual_m: float = 0.005
    max_rotation_residual_deg: float = 1.0


@dataclass(frozen=True)
class HandEyeResult:
    """``T_base_tracker``: tracker frame in the robot base; ``T_ee_body``: the rigid body in the EE frame."""

    T_base_tracker: Mat4
    T_ee_body: Mat4
    n_poses: int
    rms_position_residual_m: float
    max_rotation_residual_deg: float

    def body_in_base(self, T_tracker_body: Mat4) -> Mat4:
        """The rigid body's pose in the robot base."""
        return self.T_base_tracker @ np.asarray(T_tracker_body, dtype=np.float64)

    def ee_in_base(self, T_tracker_body: Mat4) -> Mat4:
        """The end-effector pose in the robot base for a tracked body pose (e.g. a recorded demonstration)."""
        return self.body_in_base(T_tracker_body) @ invert(self.T_ee_body)

    def to_json(self) -> dict[str, Any]:
        return {
            "T_base_tracker": self.T_base_tracker.tolist(),
            "T_ee_body": self.T_ee_body.tolist(),
            "n_poses": self.n_poses,
            "rms_position_residual_m": self.rms_position_residual_m,
            "max_rotation_residual_deg": self.max_rotation_residual_deg,
        }

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> HandEyeResult:
        try:
            return cls(
                T_base_tracker=_check_T(np.array(data["T_base_tracker"], dtype=np.float64), "T_base_tracker"),
                T_ee_body=_check_T(np.array(data["T_ee_body"], dtype=np.float64), "T_ee_body"),
                n_poses=int(data["n_poses"]),
                rms_position_residual_m=float(data["rms_position_residual_m"]),
                max_rotation_residual_deg=float(data["max_rotation_residual_deg"]),
            )
        except (KeyError, TypeError, ValueError) as err:
            raise CalibrationError(f"hand-eye calibration file is unreadable ({err}): run it again") from err


def load_hand_eye(path: str | Path) -> HandEyeResult:
    """Load a saved hand-eye result (``farm calibrate hand-eye``)."""
    p = Path(path)
    if not p.is_file():
        raise CalibrationError(f"hand-eye calibration '{p}' does not exist: run 'farm calibrate hand-eye'")
    data = json.loads(p.read_text())
    return HandEyeResult.from_json(data.get("result", data))


def invert(T: Mat4) -> Mat4:
    """Inverse of a rigid transform."""
    out = np.eye(4)
    R = T[:3, :3]
    out[:3, :3] = R.T
    out[:3, 3] = -R.T @ T[:3, 3]
    return out


def _check_T(T: Mat4, name: str) -> Mat4:
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise CalibrationError(f"{name} must be a finite 4x4 pose")
    R = T[:3, :3]
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-5) or np.linalg.det(R) < 0:
        raise CalibrationError(f"{name} has a rotation block that is not a rotation")
    return T


def rotation_angle_deg(R: npt.NDArray[np.float64]) -> float:
    """Rotation angle of a 3x3 rotation matrix in degrees."""
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0))))


def _rotation_axis(R: npt.NDArray[np.float64]) -> npt.NDArray[np.float64] | None:
    rvec, _ = cv2.Rodrigues(R)
    n = float(np.linalg.norm(rvec))
    return None if n < 1e-6 else np.asarray(rvec, dtype=np.float64).reshape(3) / n


def _project_rotation(M: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
    U, _, Vt = np.linalg.svd(M)
    R = U @ Vt
    if np.linalg.det(R) < 0:
        U[:, -1] *= -1
        R = U @ Vt
    return R


def check_pose_diversity(T_base_ee: Sequence[Mat4], config: HandEyeConfig) -> None:
    """Raise CalibrationError unless the arm poses rotate enough about at least two distinct axes."""
    n = len(T_base_ee)
    if n < config.min_poses:
        raise CalibrationError(f"hand-eye: {n} poses, need at least {config.min_poses}: capture more poses")
    R0 = T_base_ee[0][:3, :3]
    angles, axes = [], []
    for T in T_base_ee[1:]:
        dR = R0.T @ T[:3, :3]
        angles.append(rotation_angle_deg(dR))
        ax = _rotation_axis(dR)
        if ax is not None and angles[-1] > 1.0:
            axes.append(ax)
    if max(angles, default=0.0) < config.min_rotation_spread_deg:
        raise CalibrationError(
            f"hand-eye: the poses rotate at most {max(angles, default=0.0):.1f} deg (need "
            f"{config.min_rotation_spread_deg:.0f}): tilt the gripper more between poses"
        )
    spread = 0.0
    for i in range(len(axes)):
        for j in range(i + 1, len(axes)):
            spread = max(spread, float(np.degrees(np.arccos(np.clip(abs(axes[i] @ axes[j]), 0.0, 1.0)))))
    if spread < config.min_axis_spread_deg:
        raise CalibrationError(
            f"hand-eye: all rotations are about nearly one axis (spread {spread:.1f} deg): the problem is "
            "ill-conditioned; rotate the gripper about at least two different axes (roll and pitch)"
        )


def calibrate_hand_eye(
    T_base_ee: Sequence[Mat4], T_tracker_body: Sequence[Mat4], config: HandEyeConfig | None = None
) -> HandEyeResult:
    """Solve for ``T_base_tracker`` and ``T_ee_body`` from paired poses (Tsai); raises CalibrationError."""
    cfg = config or HandEyeConfig()
    if len(T_base_ee) != len(T_tracker_body):
        raise CalibrationError(f"hand-eye: {len(T_base_ee)} arm poses but {len(T_tracker_body)} tracker poses")
    A = [_check_T(np.asarray(T, dtype=np.float64), "arm pose") for T in T_base_ee]
    B = [_check_T(np.asarray(T, dtype=np.float64), "tracker pose") for T in T_tracker_body]
    check_pose_diversity(A, cfg)
    base2gripper = [invert(T) for T in A]
    R_cam2base, t_cam2base = cv2.calibrateHandEye(
        [T[:3, :3] for T in base2gripper],
        [T[:3, 3].reshape(3, 1) for T in base2gripper],
        [T[:3, :3] for T in B],
        [T[:3, 3].reshape(3, 1) for T in B],
        method=cv2.CALIB_HAND_EYE_TSAI,
    )
    X = np.eye(4)
    X[:3, :3] = _project_rotation(np.asarray(R_cam2base, dtype=np.float64))
    X[:3, 3] = np.asarray(t_cam2base, dtype=np.float64).reshape(3)
    if not np.all(np.isfinite(X)):
        raise CalibrationError("hand-eye: OpenCV returned no finite solution; capture more varied poses")
    # the body in the EE frame: average of the per-pose estimates
    Ys = [invert(a) @ X @ b for a, b in zip(A, B, strict=True)]
    Y = np.eye(4)
    Y[:3, :3] = _project_rotation(np.sum([y[:3, :3] for y in Ys], axis=0))
    Y[:3, 3] = np.mean([y[:3, 3] for y in Ys], axis=0)
    pos_res, rot_res = [], []
    for a, b in zip(A, B, strict=True):
        lhs, rhs = a @ Y, X @ b
        pos_res.append(float(np.linalg.norm(lhs[:3, 3] - rhs[:3, 3])))
        rot_res.append(rotation_angle_deg(lhs[:3, :3].T @ rhs[:3, :3]))
    rms = float(np.sqrt(np.mean(np.square(pos_res))))
    worst_rot = float(max(rot_res))
    if rms > cfg.max_position_residual_m or worst_rot > cfg.max_rotation_residual_deg:
        raise CalibrationError(
            f"hand-eye: poses are inconsistent (rms position residual {rms * 1e3:.2f} mm, worst rotation "
            f"{worst_rot:.2f} deg; allowed {cfg.max_position_residual_m * 1e3:.1f} mm / "
            f"{cfg.max_rotation_residual_deg:.1f} deg): keep the rigid body rigidly mounted, wait for the arm to "
            "rest before each capture, and check that Motive tracks the right body"
        )
    return HandEyeResult(X, Y, len(A), rms, worst_rot)
