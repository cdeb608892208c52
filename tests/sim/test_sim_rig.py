"""build_sim_rig: settings validation, the built rig, real-time mode."""

from __future__ import annotations

import itertools
import time
from pathlib import Path

import numpy as np
import pytest

from farm_core.errors import ConfigurationError
from farm_core.rig import build_rig
from sim.devices import pose_from_xyz_rpy
from sim.rig import build_sim_rig, sim_world
from sim.world import SimWorld


def test_builtin_sim_rig_has_every_device_and_the_world() -> None:
    rig = build_rig("sim")
    assert rig.is_sim
    assert set(rig.devices()) == {"camera", "tactile", "pose", "gripper", "arm"}
    world = sim_world(rig)
    assert isinstance(world, SimWorld)
    assert rig.clock is world
    assert rig.camera is not None and rig.camera.resolution == (848, 480)


def test_rig_file_settings_apply(tmp_path: Path) -> None:
    path = tmp_path / "sim.toml"
    path.write_text('name = "mysim"\nkind = "sim"\n[sim]\ncamera_width = 96\ncamera_height = 96\nseed = 7\n')
    rig = build_rig(path)
    assert rig.name == "mysim"
    assert rig.camera is not None and rig.camera.resolution == (96, 96)
    with rig:
        sim_world(rig).step_for(0.1)
        frame = rig.camera.read(timeout_s=1.0)
    assert frame.image.shape == (96, 96, 3)


def test_unknown_field_is_named() -> None:
    with pytest.raises(ConfigurationError, match=r"sim\.camera_widht"):
        build_sim_rig("sim", {"camera_widht": 96})


def test_invalid_value_is_named() -> None:
    with pytest.raises(ConfigurationError, match=r"sim\.timestep"):
        build_sim_rig("sim", {"timestep": -1.0})
    with pytest.raises(ConfigurationError, match=r"sim\.camera_height"):
        build_sim_rig("sim", {"camera_height": 4000})


def test_timestep_setting_reaches_the_model() -> None:
    rig = build_sim_rig("sim", {"timestep": 0.001})
    assert rig.world.timestep_s == pytest.approx(0.001)


def test_gripper_profile_velocity_setting_reaches_the_world() -> None:
    world = build_sim_rig("sim", {}).world
    assert world.config.gripper_profile_velocity_ticks_s == SimWorld().config.gripper_profile_velocity_ticks_s
    rig = build_sim_rig("sim", {"gripper_profile_velocity_ticks_s": 2000.0})
    assert rig.gripper is not None
    with rig.gripper:
        rig.gripper.set_goal_position(3000)
        rig.world.step_for(0.5)
        assert rig.world.gripper_profile_ticks() == pytest.approx(1000, abs=5)
        assert rig.gripper.read(timeout_s=1.0).goal_position_ticks == 3000
    with pytest.raises(ConfigurationError, match=r"sim\.gripper_profile_velocity_ticks_s"):
        build_sim_rig("sim", {"gripper_profile_velocity_ticks_s": -5.0})


def test_realtime_rig_streams_paced_to_the_wall_clock() -> None:
    rig = build_sim_rig("rt", {"realtime": True, "camera_width": 64, "camera_height": 48, "tactile_renderer": False})
    world = rig.world
    assert not world.realtime
    with rig:
        assert world.realtime
        assert rig.camera is not None and rig.pose is not None
        first = rig.pose.read(timeout_s=2.0)
        t0 = time.monotonic()
        frames = [rig.camera.read(timeout_s=2.0) for _ in range(8)]
        wall = time.monotonic() - t0
        last = rig.pose.read(timeout_s=2.0)
        sim_elapsed = (last.t_ns - first.t_ns) / 1e9
        assert all(b.t_ns > a.t_ns for a, b in itertools.pairwise(frames))
        # paced: sim time neither races ahead nor crawls (loose bounds: a shared 2-core machine); a late
        # start is caught up by design as long as it stays within the world's maximum lag
        assert 0.3 * wall < sim_elapsed < 1.5 * wall + world.config.realtime_max_lag_s + 0.1
        assert rig.tactile is not None and rig.tactile.read_latest(max_age_s=0.5).grid_gt_n is not None
    assert not world.realtime


def test_tracker_and_rigid_body_offsets_shape_the_pose_stream() -> None:
    offset = [0.1, -0.2, 0.3, 0.0, 0.0, 0.5]
    rig = build_sim_rig("sim", {"tracker_in_base_xyz_rpy": offset, "rigid_body_in_ee_xyz_rpy": [0, 0, -0.1, 0, 0, 0]})
    world = rig.world
    assert rig.pose is not None
    with rig.pose:
        world.step_for(0.05)
        s = rig.pose.read(timeout_s=1.0)
    T_base_tracker = pose_from_xyz_rpy(offset)
    T_tracker_body = np.eye(4)
    T_tracker_body[:3, :3], T_tracker_body[:3, 3] = s.rotation, s.position_m
    T_ee_body = np.linalg.inv(world.ee_pose()) @ T_base_tracker @ T_tracker_body
    np.testing.assert_allclose(T_ee_body[:3, 3], [0, 0, -0.1], atol=1e-9)
    np.testing.assert_allclose(T_ee_body[:3, :3], np.eye(3), atol=1e-9)
    with pytest.raises(ConfigurationError, match="tracker_in_base_xyz_rpy"):
        build_sim_rig("sim", {"tracker_in_base_xyz_rpy": [1, 2]})
