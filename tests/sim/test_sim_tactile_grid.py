"""The ground-truth tactile grid: dense over the contact patch, sums equal MuJoCo's pad contact force."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from sim.devices import SimTactile
from sim.gel_model import GelModelConfig, gel_contact_from_height, press_depth_m
from sim.gel_pad import CELL_SIZE_M, GRID_COLS, GRID_ROWS, PIXEL_SIZE_M
from sim.models import SceneFragment
from sim.models.umi import PAD_GEOM
from sim.world import SimWorld

# home pose: TCP at (0.45, 0, 0.25), fingers pointing down, gripper +z = world -z, pad centre 13.36 mm
# above the TCP; a box fixed in the world between the pads (x of the gripper = world y)
PAD_CENTRE_Z = 0.25 + 0.002 + 0.02272 / 2


def _world_with_box(half_x_m: float, half_z_m: float, thickness_m: float = 0.012, dz_m: float = 0.0) -> SimWorld:
    frag = SceneFragment(
        name="probe",
        worldbody=f'<body name="probe_box" pos="0.45 0 {PAD_CENTRE_Z + dz_m}"><geom name="probe_geom" type="box" '
        f'size="{half_x_m} {thickness_m / 2} {half_z_m}" rgba="0.2 0.6 0.9 1"/></body>',
    )
    return SimWorld(fragments=[frag])


def _mujoco_pad_normal_force(world: SimWorld) -> float:
    """Sum of the contact-frame normal forces of every contact touching the pad (independent of sim.world)."""
    m, d = world.model, world.data
    pad = m.geom(PAD_GEOM).id
    total = 0.0
    f6 = np.zeros(6)
    for i in range(d.ncon):
        if pad in (d.contact.geom1[i], d.contact.geom2[i]):
            mujoco.mj_contactForce(m, d, i, f6)
            total += f6[0]
    return total


def _squeeze(world: SimWorld, ticks: int = 4095) -> None:
    world.set_gripper_goal_ticks(ticks)
    world.step_for(0.6)


def test_flat_box_covering_the_pad_gives_a_dense_grid_matching_mujoco() -> None:
    world = _world_with_box(0.02, 0.02)
    _squeeze(world)
    contact = world.gel_contact()
    normal_mj = _mujoco_pad_normal_force(world)
    assert normal_mj > 2.0  # the gripper really squeezes
    grid_normal = contact.grid_n[2].sum()
    assert grid_normal < 0.0  # FEATS: negative when pressing
    assert abs(-grid_normal - normal_mj) <= 0.05 * normal_mj
    assert np.count_nonzero(contact.grid_n[2]) > 20
    assert np.all(contact.grid_n[2] <= 0.0)
    assert contact.depth_m.shape == (240, 320) and contact.depth_m.dtype == np.float32
    assert contact.depth_m.max() > 0.0
    np.testing.assert_allclose(contact.total_n, world.pad_force_n(), rtol=1e-9, atol=1e-12)


def test_small_box_gives_a_local_patch_under_it() -> None:
    # 8 mm (along the finger) x 6 mm (across) face, centred 3 mm toward the fingertip from the pad centre
    world = _world_with_box(0.003, 0.004, dz_m=-0.003)
    _squeeze(world, ticks=3900)
    contact = world.gel_contact()
    normal = contact.grid_n[2]
    nonzero = np.argwhere(normal < 0.0)
    assert 20 < len(nonzero) < 0.5 * GRID_ROWS * GRID_COLS
    # footprint: rows span ~6 mm / 0.71 mm, columns ~8 mm / 0.71 mm (+ a cell of conformance each side)
    rows = nonzero[:, 0].max() - nonzero[:, 0].min() + 1
    cols = nonzero[:, 1].max() - nonzero[:, 1].min() + 1
    assert abs(rows * CELL_SIZE_M - 0.006) < 0.003
    assert abs(cols * CELL_SIZE_M - 0.008) < 0.003
    # the patch sits toward the fingertip: sensor x (image columns) points to the tip
    centroid_col = float((np.arange(GRID_COLS) * (-normal).sum(axis=0)).sum() / (-normal).sum())
    assert centroid_col - (GRID_COLS - 1) / 2 == pytest.approx(0.003 / CELL_SIZE_M, abs=1.5)
    normal_mj = _mujoco_pad_normal_force(world)
    assert abs(-normal.sum() - normal_mj) <= 0.05 * normal_mj


def test_no_contact_gives_an_empty_grid() -> None:
    world = SimWorld()
    world.step_for(0.2)
    contact = world.gel_contact()
    assert not np.any(contact.grid_n)
    assert not np.any(world.pad_force_n())


def test_tactile_device_frames_carry_the_grid() -> None:
    world = _world_with_box(0.02, 0.02)
    with SimTactile("gel", world) as sensor:
        _squeeze(world)
        frame = sensor.read(timeout_s=1.0)
        assert frame.grid_gt_n is not None
        assert frame.grid_gt_n[2].sum() < -2.0
        assert sensor.last_contact is not None
        np.testing.assert_array_equal(sensor.last_contact.grid_n, frame.grid_gt_n)


def test_gel_indentation_follows_the_gel_model_and_shear_drags_the_gel() -> None:
    world = _world_with_box(0.003, 0.004)
    _squeeze(world, ticks=3900)
    contact = world.gel_contact()
    fz = world.pad_force_n()[2]
    gel = world.config.gel
    # Winkler layer: stiffness * integral(indentation dA) = |fz| (the tactile data generator's model)
    pressed = gel.stiffness_n_per_m3 * float(contact.depth_m.sum(dtype=np.float64)) * PIXEL_SIZE_M**2
    assert pressed == pytest.approx(abs(fz), rel=0.1)
    assert 0.0 < contact.depth_m.max() <= gel.max_depth_m + 1e-6


def test_press_depth_balances_the_force_or_stops_at_the_cap() -> None:
    """The closed-form press depth is where the gel's Winkler force equals the pad force."""
    rng = np.random.default_rng(4)
    k, area, cap = 3.0e8, (5 * PIXEL_SIZE_M) ** 2, 1.6e-3
    for _ in range(20):
        h = rng.uniform(-0.2e-3, 2e-3, (48, 64)).astype(np.float32)
        force = float(rng.uniform(0.05, 20.0))
        d = press_depth_m(h, force, k, cap, area)
        reached = k * float(np.clip(d - h.astype(np.float64), 0.0, None).sum()) * area
        if d < float(h.min()) + cap - 1e-12:
            assert reached == pytest.approx(force, rel=1e-9)
        else:  # even the deepest press allowed cannot reach the force
            assert reached <= force * (1 + 1e-9)
    flat = np.full((48, 64), 1e-3, np.float32)
    assert press_depth_m(flat, 1e6, k, cap, area) == pytest.approx(1e-3 + cap)
    assert press_depth_m(flat, 0.0, k, cap, area) == 0.0


def test_gel_model_shear_follows_the_tangential_force() -> None:
    height = np.full((48, 64), 1.0, dtype=np.float32)
    height[18:30, 24:40] = -1e-4  # a flat patch touching the gel
    contact = gel_contact_from_height(height, (0.8, -0.3, -5.0), GelModelConfig())
    np.testing.assert_allclose(contact.total_n, (0.8, -0.3, -5.0), atol=1e-9)
    assert contact.shear_m is not None
    u = contact.shear_m[110:130, 150:170].reshape(-1, 2).mean(axis=0)
    assert u[0] > 0 > u[1] and u[0] / -u[1] == pytest.approx(0.8 / 0.3, rel=0.05)
    assert not np.any(gel_contact_from_height(height, (0.0, 0.0, 0.0), GelModelConfig()).grid_n)


def test_rig_tactile_frames_have_images_when_sim_tactile_has_a_renderer() -> None:
    from sim.rig import build_sim_rig, default_tactile_renderer

    renderer = default_tactile_renderer()
    rig = build_sim_rig("sim", {"camera_width": 64, "camera_height": 48})
    assert rig.tactile is not None
    with rig.tactile:
        rig.world.step_for(0.05)
        frame = rig.tactile.read(timeout_s=1.0)
    if renderer is None:
        assert frame.image is None
    else:
        assert frame.image is not None and frame.image.shape == (240, 320, 3) and frame.image.dtype == np.uint8
    off = build_sim_rig("sim", {"tactile_renderer": False})
    assert off.tactile is not None
    with off.tactile:
        off.world.step_for(0.05)
        assert off.tactile.read(timeout_s=1.0).image is None


@pytest.mark.parametrize("cone", ["elliptic", "pyramidal"])
def test_pad_force_matches_mj_contact_force_for_both_friction_cones(cone: str) -> None:
    world = _world_with_box(0.02, 0.02)
    if cone == "pyramidal":
        world.model.opt.cone = mujoco.mjtCone.mjCONE_PYRAMIDAL
    _squeeze(world)
    m, d = world.model, world.data
    pad = m.geom(PAD_GEOM).id
    total = np.zeros(3)
    f6 = np.zeros(6)
    for i in range(d.ncon):
        if pad in (d.contact.geom1[i], d.contact.geom2[i]):
            mujoco.mj_contactForce(m, d, i, f6)
            f_world = d.contact.frame[i].reshape(3, 3).T @ f6[:3]
            total += -f_world if d.contact.geom1[i] == pad else f_world
    R = world.gel_rotation()
    np.testing.assert_allclose(world.pad_force_n(), R.T @ total, rtol=1e-9, atol=1e-9)
    assert world.pad_force_n()[2] < -2.0
