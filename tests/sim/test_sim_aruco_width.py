"""Grip width from the two ArUco markers in the rendered wrist image vs the true finger gap."""

from __future__ import annotations

import numpy as np
import pytest

from farm_core.calibration.aruco_width import (
    ArucoWidthConfig,
    ArucoWidthMeter,
    CameraIntrinsics,
    MarkersNotVisibleError,
)
from sim.world import SimWorld


def _meter(world: SimWorld, width: int = 848, height: int = 480) -> ArucoWidthMeter:
    mc = world.config.model
    cfg = ArucoWidthConfig(
        intrinsics=CameraIntrinsics(*world.camera_intrinsics(width, height)),
        marker_size_m=mc.marker_size_m,
        width_offset_m=2 * mc.marker_offset_m,
    )
    assert world.aruco_width_config(width, height) == cfg
    return ArucoWidthMeter(cfg)


def test_aruco_width_matches_the_finger_gap_across_the_range() -> None:
    world = SimWorld()
    meter = _meter(world)
    gaps = []
    for ticks in np.linspace(0, world.config.ticks_max, 7).round().astype(int):
        world.set_gripper_goal_ticks(int(ticks))
        world.step_for(0.4)
        image = world.render_wrist(848, 480)
        assert image.shape == (480, 848, 3)
        m = meter.measure(image)
        gap = world.finger_gap_m()
        gaps.append(gap)
        assert abs(m.width_m - gap) < 0.002, (ticks, m.width_m, gap)
        assert set(m.centres_m) == {0, 1}
    assert max(gaps) > 0.08 and min(gaps) < 0.01  # the sweep really covered the stroke


def test_aruco_width_on_a_tilted_gripper() -> None:
    world = SimWorld()
    T = world.ee_pose()
    c, s = np.cos(0.5), np.sin(0.5)
    T[:3, :3] = T[:3, :3] @ np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
    world.set_ee_target(T)
    world.set_gripper_goal_ticks(1500)
    world.step_for(1.0)
    m = _meter(world).measure(world.render_wrist())
    assert abs(m.width_m - world.finger_gap_m()) < 0.002


def test_aruco_width_at_half_resolution() -> None:
    world = SimWorld()
    meter = ArucoWidthMeter(world.aruco_width_config(424, 240))
    world.set_gripper_goal_ticks(2000)
    world.step_for(0.5)
    assert abs(meter.measure(world.render_wrist(424, 240)).width_m - world.finger_gap_m()) < 0.003


def test_missing_markers_raise_a_clear_error() -> None:
    world = SimWorld()
    meter = _meter(world)
    image = world.render_wrist()
    image[:, 424:] = 128  # hide the right half (marker 0 on the left finger sits there)
    with pytest.raises(MarkersNotVisibleError, match=r"\[0\] not visible"):
        meter.measure(image)
    with pytest.raises(MarkersNotVisibleError, match="not visible"):
        meter.measure(np.zeros((480, 848, 3), dtype=np.uint8))
