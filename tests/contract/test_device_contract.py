"""The device contract, run over every implementation (simulated twins, drivers on emulators).

Everything here is about ``farm_core.devices.interfaces``: lifecycle, errors before connect, blocking and
latest reads with increasing sim/host timestamps, and the kind-specific behaviour (images, poses,
gripper goal -> present position, arm target tracking, error and recovery).
"""

from __future__ import annotations

import itertools
import threading
import time

import numpy as np
import pytest

from farm_core.devices.interfaces import Arm, Camera, Gripper, PoseTracker, TactileSensor
from farm_core.errors import DeviceError, NotConnectedError, SafetyError, StaleSampleError
from tests.contract.harness import DeviceCase, Harness

INTERFACES = {"camera": Camera, "tactile": TactileSensor, "pose": PoseTracker, "gripper": Gripper, "arm": Arm}


def test_implements_its_interface(device_case: DeviceCase, harness: Harness) -> None:
    assert isinstance(harness.device, INTERFACES[device_case.kind])
    assert harness.device.kind == device_case.kind


def test_connect_and_disconnect_are_idempotent(harness: Harness) -> None:
    dev = harness.device
    assert not dev.connected
    dev.connect()
    dev.connect()
    assert dev.connected
    dev.disconnect()
    dev.disconnect()
    assert not dev.connected
    dev.connect()  # a device can be reconnected
    harness.advance(3 * harness.sample_period_s)
    assert dev.read(timeout_s=1.0).t_ns > 0


def test_context_manager_connects_and_disconnects(harness: Harness) -> None:
    with harness.device as dev:
        assert dev is harness.device
        assert dev.connected
    assert not harness.device.connected


def test_use_before_connect_raises(device_case: DeviceCase, harness: Harness) -> None:
    dev = harness.device
    with pytest.raises(NotConnectedError, match="connect"):
        dev.read(timeout_s=0.01)
    with pytest.raises(NotConnectedError):
        dev.read_latest(1.0)
    if device_case.kind == "gripper":
        for call in (lambda: dev.set_goal_position(100), dev.present_position, dev.present_load, dev.width):
            with pytest.raises(NotConnectedError):
                call()
        with pytest.raises(NotConnectedError):
            dev.set_torque(True)
    if device_case.kind == "arm":
        with pytest.raises(NotConnectedError):
            dev.send_target(np.eye(4))
        with pytest.raises(NotConnectedError):
            dev.current_pose()
        with pytest.raises(NotConnectedError):
            dev.stop()


def test_use_after_disconnect_raises(harness: Harness) -> None:
    dev = harness.device
    dev.connect()
    harness.advance(2 * harness.sample_period_s)
    dev.disconnect()
    with pytest.raises(NotConnectedError):
        dev.read(timeout_s=0.01)


def test_read_returns_newer_samples_with_increasing_time(harness: Harness) -> None:
    dev = harness.device
    dev.connect()
    stamps = []
    for _ in range(4):
        harness.advance(2 * harness.sample_period_s)
        stamps.append(dev.read(timeout_s=1.0).t_ns)
    assert all(b > a for a, b in itertools.pairwise(stamps)), stamps
    assert stamps[-1] <= dev.clock.now_ns()
    assert dev.sample_count >= 4


def test_read_blocks_until_the_next_sample(harness: Harness) -> None:
    dev = harness.device
    dev.connect()
    harness.advance(2 * harness.sample_period_s)
    first = dev.read(timeout_s=1.0)
    producer = threading.Timer(0.1, lambda: harness.advance(3 * harness.sample_period_s))
    producer.start()
    try:
        nxt = dev.read(timeout_s=5.0)
    finally:
        producer.join()
    assert nxt.t_ns > first.t_ns


def test_read_times_out_when_nothing_new_arrives(harness: Harness) -> None:
    dev = harness.device
    dev.connect()
    harness.advance(2 * harness.sample_period_s)
    dev.read(timeout_s=1.0)
    harness.stall(5 * harness.sample_period_s)
    t0 = time.monotonic()
    with pytest.raises(DeviceError, match="no new sample"):
        dev.read(timeout_s=0.2)
    assert time.monotonic() - t0 >= 0.15


def test_read_latest_is_fresh_then_goes_stale(harness: Harness) -> None:
    dev = harness.device
    dev.connect()
    harness.advance(3 * harness.sample_period_s)
    sample = dev.read_latest(max_age_s=2 * harness.sample_period_s)
    assert sample.t_ns <= dev.clock.now_ns()
    harness.stall(10 * harness.sample_period_s)
    with pytest.raises(StaleSampleError, match="old"):
        dev.read_latest(max_age_s=2 * harness.sample_period_s)
    # a generous age still returns the newest (old) sample
    assert dev.read_latest(max_age_s=60.0).t_ns >= sample.t_ns


@pytest.mark.kinds("camera")
def test_camera_frames_are_rgb_at_the_resolution(harness: Harness) -> None:
    cam = harness.device
    width, height = cam.resolution
    assert cam.rate_hz > 0
    with cam:
        harness.advance(2 * harness.sample_period_s)
        frame = cam.read(timeout_s=1.0)
    assert frame.image.shape == (height, width, 3)
    assert frame.image.dtype == np.uint8
    assert frame.image.std() > 1.0  # not a blank frame


@pytest.mark.kinds("tactile")
def test_tactile_frames(harness: Harness) -> None:
    sensor = harness.device
    assert sensor.rate_hz > 0
    with sensor:
        harness.advance(2 * harness.sample_period_s)
        frame = sensor.read(timeout_s=1.0)
    if frame.image is not None:
        assert frame.image.ndim == 3 and frame.image.shape[2] == 3 and frame.image.dtype == np.uint8
    if frame.grid_gt_n is not None:
        assert frame.grid_gt_n.shape == (3, 24, 32)
        assert frame.grid_gt_n[2].max() <= 0.0  # FEATS sign: normal never positive


@pytest.mark.kinds("pose")
def test_pose_samples_are_rigid_transforms(harness: Harness) -> None:
    tracker = harness.device
    assert tracker.rate_hz > 0
    with tracker:
        harness.advance(3 * harness.sample_period_s)
        s = tracker.read(timeout_s=1.0)
    assert s.position_m.shape == (3,)
    assert s.rotation.shape == (3, 3)
    np.testing.assert_allclose(s.rotation @ s.rotation.T, np.eye(3), atol=1e-6)
    assert np.linalg.det(s.rotation) == pytest.approx(1.0, abs=1e-6)


@pytest.mark.kinds("gripper")
def test_gripper_goal_moves_present_position(harness: Harness) -> None:
    g = harness.device
    tol = harness.position_tolerance_ticks
    with g:
        g.set_torque(True)
        start = g.present_position()
        lo = g.width_map.ticks(g.width_map.max_width_m)
        hi = g.width_map.ticks(g.width_map.min_width_m)
        goal = round(lo + 0.6 * (hi - lo))
        g.set_goal_position(goal)
        harness.advance(1.0)
        assert abs(g.present_position() - goal) <= tol, (start, goal, g.present_position())
        state = g.read(timeout_s=1.0)
        assert state.goal_position_ticks == goal
        assert abs(state.present_position_ticks - goal) <= tol
        assert state.torque_enabled
        assert state.width_m == pytest.approx(g.width_map.width_m(state.present_position_ticks))
        # width commands go through the width map
        target_w = 0.5 * (g.width_map.min_width_m + g.width_map.max_width_m)
        ticks = g.set_width(target_w)
        assert ticks == g.width_map.ticks(target_w)
        harness.advance(1.0)
        per_tick_m = 1.0 / abs(g.width_map.ticks_per_m)
        assert g.width() == pytest.approx(target_w, abs=(tol + 1) * per_tick_m)


@pytest.mark.kinds("gripper")
def test_gripper_torque_off_reports_it(harness: Harness) -> None:
    g = harness.device
    with g:
        g.set_torque(False)
        harness.advance(5 * harness.sample_period_s)
        state = g.read(timeout_s=1.0)
        assert not state.torque_enabled
        assert g.present_load() == pytest.approx(0.0, abs=1.0)
        g.set_torque(True)
        harness.advance(5 * harness.sample_period_s)
        assert g.read(timeout_s=1.0).torque_enabled


@pytest.mark.kinds("arm")
def test_arm_tracks_cartesian_targets(harness: Harness) -> None:
    arm = harness.device
    with arm:
        harness.advance(5 * harness.sample_period_s)
        assert arm.error is None
        T0 = arm.current_pose()
        assert T0.shape == (4, 4)
        target = T0.copy()
        target[:3, 3] += np.array([0.03, -0.02, 0.04])
        arm.send_target(target)
        harness.advance(2.0)
        T = arm.current_pose()
        assert np.linalg.norm(T[:3, 3] - target[:3, 3]) < 0.005
        R_err = T[:3, :3].T @ target[:3, :3]
        assert np.degrees(np.arccos(np.clip((np.trace(R_err) - 1) / 2, -1, 1))) < 2.0
        state = arm.read(timeout_s=1.0)
        assert state.T_base_ee.shape == (4, 4) and state.wrench_ee.shape == (6,)
        assert np.linalg.norm(state.T_base_ee[:3, 3] - target[:3, 3]) < 0.005
        # stop holds the current pose
        far = T.copy()
        far[2, 3] += 0.1
        arm.send_target(far)
        harness.advance(0.05)
        arm.stop()
        held = arm.current_pose()
        harness.advance(1.0)
        assert np.linalg.norm(arm.current_pose()[:3, 3] - held[:3, 3]) < 0.01


@pytest.mark.kinds("arm")
def test_arm_error_refuses_targets_until_recovered(harness: Harness) -> None:
    arm = harness.device
    assert harness.provoke_error is not None, "an arm case must say how to provoke its error state"
    with arm:
        harness.advance(5 * harness.sample_period_s)
        harness.provoke_error()
        assert arm.error
        assert arm.read(timeout_s=1.0).error
        with pytest.raises(SafetyError, match="recover"):
            arm.send_target(arm.current_pose())
        arm.recover()
        assert arm.error is None
        T = arm.current_pose()
        T[2, 3] += 0.1
        arm.send_target(T)
        harness.advance(1.0)
        assert arm.error is None
        assert np.linalg.norm(arm.current_pose()[:3, 3] - T[:3, 3]) < 0.005
