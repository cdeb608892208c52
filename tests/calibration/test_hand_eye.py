"""Hand-eye (Tsai) from the OptiTrack frame to the robot base: synthetic ground truth, refusals, the flow."""

from __future__ import annotations

import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from farm_core.calibration.flows import HandEyeCalibrationFlow
from farm_core.calibration.hand_eye import (
    HandEyeConfig,
    calibrate_hand_eye,
    invert,
    load_hand_eye,
    rotation_angle_deg,
)
from farm_core.devices.emulators.natnet_server import (
    NatNetServer,
    NatNetServerConfig,
    RigidBodyState,
    rotation_to_quat_xyzw,
)
from farm_core.devices.optitrack import OptiTrackPose
from farm_core.errors import CalibrationError


def pose(rvec: np.ndarray, t: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(np.asarray(rvec, dtype=np.float64).reshape(3, 1))[0]
    T[:3, 3] = t
    return T


# the unknowns: OptiTrack's world in the robot base (Y-up Motive frame, 2 m away) and the body on the gripper
X_TRUE = pose(np.array([np.pi / 2, 0.0, 0.0]) + np.array([0.0, 0.1, -0.2]), np.array([1.5, -0.4, 0.2]))
Y_TRUE = pose(np.array([0.1, -0.3, 0.2]), np.array([0.02, -0.01, 0.09]))


def synthetic_pairs(n: int, rng: np.random.Generator, noise_m: float = 0.0, noise_rad: float = 0.0):  # type: ignore[no-untyped-def]
    arm, body = [], []
    for _ in range(n):
        A = pose(
            np.array([np.pi, 0.0, 0.0]) + rng.uniform(-0.5, 0.5, 3), rng.uniform([0.3, -0.3, 0.2], [0.7, 0.3, 0.6])
        )
        B = invert(X_TRUE) @ A @ Y_TRUE
        B = pose(
            cv2.Rodrigues(B[:3, :3])[0].reshape(3) + rng.normal(0, noise_rad, 3), B[:3, 3] + rng.normal(0, noise_m, 3)
        )
        arm.append(A)
        body.append(B)
    return arm, body


def test_tsai_recovers_the_ground_truth() -> None:
    arm, body = synthetic_pairs(12, np.random.default_rng(0))
    res = calibrate_hand_eye(arm, body)
    assert np.allclose(res.T_base_tracker, X_TRUE, atol=1e-6)
    assert np.allclose(res.T_ee_body, Y_TRUE, atol=1e-6)
    assert res.rms_position_residual_m < 1e-6 and res.n_poses == 12


def test_tsai_with_tracker_noise_is_accurate_to_millimetres() -> None:
    arm, body = synthetic_pairs(20, np.random.default_rng(1), noise_m=0.0003, noise_rad=0.001)
    res = calibrate_hand_eye(arm, body)
    assert np.linalg.norm(res.T_base_tracker[:3, 3] - X_TRUE[:3, 3]) < 0.004  # 1 mrad noise x 1.5 m lever
    assert rotation_angle_deg(res.T_base_tracker[:3, :3].T @ X_TRUE[:3, :3]) < 0.3
    # a demonstration pose recorded in the tracker frame maps to the robot base
    T_tracker_body = invert(X_TRUE) @ pose(np.array([np.pi, 0, 0]), np.array([0.5, 0.0, 0.3])) @ Y_TRUE
    assert np.allclose(res.ee_in_base(T_tracker_body)[:3, 3], [0.5, 0.0, 0.3], atol=0.003)


def test_ill_conditioned_pose_sets_are_refused() -> None:
    rng = np.random.default_rng(2)
    arm, body = synthetic_pairs(3, rng)
    with pytest.raises(CalibrationError, match="need at least 5"):
        calibrate_hand_eye(arm, body)
    # pure translations: no rotation, nothing to solve with
    arm = [pose(np.array([np.pi, 0, 0]), rng.uniform(0.2, 0.6, 3)) for _ in range(8)]
    body = [invert(X_TRUE) @ a @ Y_TRUE for a in arm]
    with pytest.raises(CalibrationError, match="rotate at most"):
        calibrate_hand_eye(arm, body)
    # rotations about a single axis only
    arm = [pose(np.array([0.0, 0.0, a]), rng.uniform(0.2, 0.6, 3)) for a in np.linspace(0, 1.2, 8)]
    body = [invert(X_TRUE) @ a @ Y_TRUE for a in arm]
    with pytest.raises(CalibrationError, match="one axis"):
        calibrate_hand_eye(arm, body)


def test_inconsistent_poses_are_refused() -> None:
    arm, body = synthetic_pairs(10, np.random.default_rng(3))
    body[4] = body[4] @ pose(np.zeros(3), np.array([0.05, 0.0, 0.0]))  # the body slipped on the gripper
    with pytest.raises(CalibrationError, match="inconsistent"):
        calibrate_hand_eye(arm, body, HandEyeConfig())
    with pytest.raises(CalibrationError, match="arm poses but"):
        calibrate_hand_eye(arm, body[:-1])


def test_hand_eye_flow_with_the_sim_arm_and_optitrack_over_natnet(tmp_path: Path) -> None:
    from sim.devices import SimArm
    from sim.world import SimWorld

    world = SimWorld()
    arm = SimArm("arm", world)
    cfg = NatNetServerConfig(bodies=[RigidBodyState(2, "gripper")])
    try:
        with NatNetServer(cfg) as srv, OptiTrackPose.from_settings("p", {"command_port": srv.command_port}) as tracker:
            arm.connect()
            world.step_for(0.2)
            home = arm.current_pose()
            rng = np.random.default_rng(4)
            flow = HandEyeCalibrationFlow(arm, tracker, tmp_path, n_poses=7)
            step = flow.start()
            assert "Pose 1/7" in step.instruction
            while flow.state == "running":
                target = home.copy()
                target[:3, :3] = home[:3, :3] @ cv2.Rodrigues(rng.uniform(-0.35, 0.35, 3).reshape(3, 1))[0]
                target[:3, 3] += rng.uniform(-0.05, 0.05, 3)
                arm.send_target(target)
                world.step_for(1.5)
                # where Motive sees the body when the arm rests there
                B = invert(X_TRUE) @ arm.current_pose() @ Y_TRUE
                srv.set_pose(2, tuple(B[:3, 3]), rotation_to_quat_xyzw(B[:3, :3]))
                time.sleep(0.05)
                tracker.read(timeout_s=1.0)
                step = flow.capture()
            record = flow.finish()
        result = load_hand_eye(record.path)
        assert record.path == tmp_path / "hand_eye.json"
        assert np.linalg.norm(result.T_base_tracker[:3, 3] - X_TRUE[:3, 3]) < 0.003
        assert rotation_angle_deg(result.T_base_tracker[:3, :3].T @ X_TRUE[:3, :3]) < 0.5
    finally:
        arm.disconnect()
        world.close()
