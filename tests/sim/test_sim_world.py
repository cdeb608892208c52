"""SimWorld API: clock, hooks, commands, gripper mechanics, arm tracking, errors."""

from __future__ import annotations

import time

import numpy as np
import pytest

from farm_core.errors import ConfigurationError, DeviceError
from sim.models import SceneFragment, umi
from sim.tasks import physics as ph
from sim.world import SimWorld
from sim.world_config import WorldConfig


def test_clock_is_integer_steps_and_monotonic_across_resets() -> None:
    world = SimWorld()
    t0 = world.now_ns()
    world.step(10)
    assert world.now_ns() - t0 == 10 * round(world.timestep_s * 1e9)
    world.step_for(0.1)
    before = world.now_ns()
    world.reset(1)
    assert world.now_ns() == before
    assert world.time_s == 0.0
    world.step(1)
    assert world.now_ns() > before


def test_hooks_run_every_step_and_can_be_removed() -> None:
    world = SimWorld()
    calls: list[str] = []
    pre = world.add_pre_step_hook(lambda w: calls.append("pre"))
    post = world.add_post_step_hook(lambda w: calls.append("post"))
    world.step(5)
    assert calls == ["pre", "post"] * 5
    world.remove_hook(pre)
    world.remove_hook(post)
    world.step(5)
    assert len(calls) == 10
    seen: list[float] = []
    world.add_reset_hook(lambda w, rng: seen.append(float(rng.uniform())))
    world.reset(5)
    world.reset(5)
    world.reset(6)
    assert seen[0] == seen[1] != seen[2]


def test_publishers_fire_at_their_rate() -> None:
    world = SimWorld()
    stamps: list[int] = []
    world.add_publisher(50.0, stamps.append)
    world.step_for(1.0)
    assert len(stamps) in (50, 51)
    assert np.allclose(np.diff(stamps), 20_000_000)
    world.step_for(0.5, publish=False)
    assert len(stamps) in (50, 51)


def test_publications_are_logged_with_their_host_time_once_asked() -> None:
    world = SimWorld()
    fast: list[int] = []
    world.add_publisher(50.0, fast.append, name="fast")
    world.add_publisher(10.0, lambda t: None, name="slow")
    world.step_for(0.2)
    log = world.log_publications()
    assert not log and world.log_publications() is log  # nothing from before; one log
    before = time.monotonic_ns()
    world.step_for(0.5)
    names = [name for name, _, _ in log]
    assert names.count("fast") in (25, 26) and names.count("slow") in (5, 6)
    assert [t for name, t, _ in log if name == "fast"] == fast[-names.count("fast") :]
    hosts = [h for _, _, h in log]
    assert hosts == sorted(hosts) and before <= hosts[0] <= hosts[-1] <= time.monotonic_ns()


def test_gripper_closes_to_goal_and_springs_open_with_torque_off() -> None:
    world = SimWorld()
    wm = world.true_width_map
    assert world.finger_gap_m() == pytest.approx(wm.max_width_m, abs=1e-4)
    world.set_gripper_goal_ticks(wm.ticks(0.03))
    world.step_for(0.8)
    assert world.finger_gap_m() == pytest.approx(0.03, abs=0.001)
    assert wm.width_m(world.gripper_present_ticks()) == pytest.approx(world.finger_gap_m(), abs=0.001)
    assert world.gripper_load() > 0  # holding against the opening springs
    world.set_gripper_torque(False)
    world.step_for(1.5)
    assert world.finger_gap_m() == pytest.approx(wm.max_width_m, abs=0.002)
    assert world.gripper_load() == 0.0
    world.set_gripper_goal_ticks(99999)
    assert world.gripper_goal_ticks() == world.config.ticks_max


def test_gripper_goal_is_approached_at_the_profile_velocity() -> None:
    world = SimWorld()
    v = world.config.gripper_profile_velocity_ticks_s
    # the default is the speed the tasks were tuned with: 0.18 m/s of finger gap on the true width map
    assert v / abs(world.true_width_map.ticks_per_m) == pytest.approx(0.18)
    world.set_gripper_goal_ticks(4000)
    assert world.gripper_goal_ticks() == 4000  # the Goal Position register holds the goal at once
    assert world.gripper_profile_ticks() == 0  # the profile starts on the next physics step
    world.step_for(0.1)
    assert world.gripper_profile_ticks() == pytest.approx(0.1 * v, abs=v * world.timestep_s + 1)
    closed_m = world.true_width_map.max_width_m - world.finger_gap_m()
    assert 0.01 < closed_m <= 0.1 * 0.18 + 0.001  # the fingers follow the profile, not the whole stroke at once
    world.step_for(0.5)
    assert world.gripper_profile_ticks() == 4000
    world.set_gripper_goal_ticks(1000)  # opening is profiled too
    world.step_for(0.1)
    assert world.gripper_profile_ticks() == pytest.approx(4000 - 0.1 * v, abs=v * world.timestep_s + 1)
    world.reset(0)
    assert world.gripper_goal_ticks() == 0 and world.gripper_profile_ticks() == 0
    # without a profile the set point jumps to the goal and only the force-capped actuator limits the speed
    fast = SimWorld(WorldConfig(gripper_profile_velocity_ticks_s=0.0))
    fast.set_gripper_goal_ticks(4000)
    assert fast.gripper_profile_ticks() == 4000
    fast.step_for(0.1)
    assert fast.true_width_map.max_width_m - fast.finger_gap_m() > 2 * closed_m
    with pytest.raises(ConfigurationError, match="gripper_profile_velocity_ticks_s"):
        WorldConfig(gripper_profile_velocity_ticks_s=-1.0)


def test_ee_wrench_about_any_point_matches_the_per_contact_sum() -> None:
    """The vectorised wrench (efc forces, one product for the torques) against mj_contactForce per contact."""
    probe = SceneFragment(
        name="probe",
        worldbody='<body name="probe_box" pos="0.45 0.004 0.2634"><geom type="box" size="0.004 0.006 0.005"/></body>',
    )
    world = SimWorld(fragments=[probe])
    world.set_gripper_goal_ticks(3900)
    world.step_for(0.8)
    m, d = world.model, world.data
    gripper = ph.bodies_geoms(m, ph.subtree_bodies(m, ph.body_id(m, umi.GRIPPER_BODY)))
    flange = np.array(d.site_xpos[ph.site_id(m, umi.FLANGE_SITE)])
    tcp = world.ee_pose()[:3, 3]
    np.testing.assert_allclose(flange, tcp - umi.FLANGE_BACK_M * world.ee_pose()[:3, 2], atol=1e-9)
    at_tcp = world.ee_wrench()
    at_flange = world.ee_wrench(flange)
    assert np.linalg.norm(at_tcp[:3]) > 0.1 and np.linalg.norm(at_flange[3:]) > 1e-3  # a real, off-centre squeeze
    np.testing.assert_allclose(at_tcp, ph.wrench_on(m, d, gripper, tcp), rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(at_flange, ph.wrench_on(m, d, gripper, flange), rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(at_flange[3:], at_tcp[3:] + np.cross(tcp - flange, at_tcp[:3]), atol=1e-12)


def test_contact_loads_equal_the_pad_force_and_the_wrench() -> None:
    """The one-pass loads a task hook reads every step equal pad_force_n and ee_wrench, in a squeeze."""
    probe = SceneFragment(
        name="probe",
        worldbody='<body name="probe_box" pos="0.45 0.004 0.2634"><geom type="box" size="0.004 0.006 0.005"/></body>',
    )
    world = SimWorld(fragments=[probe])
    assert all(not np.any(v) for v in world.contact_loads())
    world.set_gripper_goal_ticks(3900)
    world.step_for(0.8)
    flange = np.array(world.data.site_xpos[ph.site_id(world.model, umi.FLANGE_SITE)])
    pad, wrench = world.contact_loads(flange)
    assert pad[2] < -0.1  # pressed
    np.testing.assert_allclose(pad, world.pad_force_n(), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(
        wrench,
        ph.wrench_on(
            world.model,
            world.data,
            ph.bodies_geoms(world.model, ph.subtree_bodies(world.model, ph.body_id(world.model, umi.GRIPPER_BODY))),
            flange,
        ),
        rtol=1e-9,
        atol=1e-12,
    )


def test_arm_follows_the_target_speed_limited() -> None:
    world = SimWorld()
    T = world.ee_pose()
    T[0, 3] += 0.2
    world.set_ee_target(T)
    world.step_for(0.1)
    moved = world.ee_pose()[0, 3] - (T[0, 3] - 0.2)
    assert 0.0 < moved < world.config.arm_max_speed_mps * 0.1 + 0.005
    world.step_for(1.0)
    np.testing.assert_allclose(world.ee_pose()[:3, 3], T[:3, 3], atol=0.002)
    with pytest.raises(ValueError, match="4x4"):
        world.set_ee_target(np.eye(3))
    bad = np.eye(4)
    bad[:3, :3] *= 2
    with pytest.raises(ValueError, match="orthonormal"):
        world.set_ee_target(bad)


def test_pressing_the_table_shows_in_the_wrench() -> None:
    world = SimWorld()
    T = world.ee_pose()
    T[2, 3] = -0.005  # fingertips 5 mm into the table
    world.set_ee_target(T)
    world.step_for(1.5)
    wrench = world.ee_wrench()
    assert wrench[2] > 5.0  # the table pushes up


def test_step_is_refused_while_realtime() -> None:
    world = SimWorld()
    world.start_realtime()
    try:
        assert world.realtime
        with pytest.raises(DeviceError, match="stop_realtime"):
            world.step(1)
    finally:
        world.stop_realtime()
    assert not world.realtime
    world.step(1)


def test_fragments_add_objects_and_bad_mjcf_is_reported() -> None:
    from sim.models import SceneFragment

    frag = SceneFragment(
        name="x", worldbody='<body name="x_ball" pos="0.3 0 0.05"><freejoint/><geom size="0.01"/></body>'
    )
    world = SimWorld(fragments=[frag])
    world.step_for(0.5)
    assert world.body_pose("x_ball")[2, 3] == pytest.approx(0.01, abs=0.002)  # fell onto the table
    with pytest.raises(ValueError, match="did not compile"):
        SimWorld(fragments=[SceneFragment(name="bad", worldbody="<body><geom type='nonsense'/></body>")])


def test_emergency_stop_needs_no_lock_and_holds_the_arm() -> None:
    """From another thread while the step lock is held: torque goes off at once, the set point freezes."""
    import threading

    from sim.world import SimWorld
    from sim.world_config import WorldConfig

    world = SimWorld(WorldConfig(seed=0))
    try:
        world.reset(0)
        world.set_gripper_torque(True)
        far = world.ee_pose()
        far[2, 3] += 0.2
        world.set_ee_target(far)
        world.step_for(0.05)
        with world.lock:  # as the real-time thread holds it while rendering
            done = threading.Event()
            threading.Thread(target=lambda: (world.emergency_stop(), done.set())).start()
            assert done.wait(1.0)
            assert not world.gripper_torque_enabled
        world.step(1)
        held = world.ee_target()
        assert held[2, 3] < far[2, 3] - 0.05  # the target no longer points at the far pose
        world.step_for(0.2)
        assert abs(world.ee_target()[2, 3] - held[2, 3]) < 1e-9
    finally:
        world.close()
