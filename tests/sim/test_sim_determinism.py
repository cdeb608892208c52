"""A seeded run is deterministic: same seed -> identical trajectories, widths and force grids."""

from __future__ import annotations

import numpy as np

from sim.devices import SimGripper, SimPose, SimTactile
from sim.models import SceneFragment
from sim.world import SimWorld


def _run(seed: int) -> dict[str, np.ndarray]:
    frag = SceneFragment(
        name="det",
        worldbody='<body name="det_box" pos="0.45 0 0.02"><freejoint/>'
        '<geom type="box" size="0.015 0.012 0.02" mass="0.05" rgba="0.9 0.3 0.2 1"/></body>',
    )
    world = SimWorld(fragments=[frag])

    def place(w: SimWorld, rng: np.random.Generator) -> None:
        T = np.eye(4)
        T[:3, 3] = [0.45 + rng.uniform(-0.004, 0.004), rng.uniform(-0.003, 0.003), 0.02]
        w.set_free_body_pose("det_box", T)

    world.add_reset_hook(place)
    world.reset(seed)
    pose, gripper, tactile = SimPose("p", world), SimGripper("g", world), SimTactile("t", world)
    traj, widths, grids, box = [], [], [], []
    with pose, gripper, tactile:
        home = world.ee_pose()
        for k in range(60):  # 2.4 s at 25 Hz: descend, close, lift
            T = home.copy()
            T[2, 3] = max(0.03, 0.25 - 0.01 * k) if k < 40 else 0.03 + 0.004 * (k - 40)
            world.set_ee_target(T)
            gripper.set_goal_position(3600 if k >= 28 else 0)
            world.step_for(0.04)
            traj.append(pose.read_latest(0.05).position_m)
            widths.append(gripper.read_latest(0.05).width_m)
            frame = tactile.read_latest(0.05)
            assert frame.grid_gt_n is not None
            grids.append(frame.grid_gt_n)
            box.append(world.body_pose("det_box")[:3, 3])
    return {"traj": np.array(traj), "width": np.array(widths), "grid": np.array(grids), "box": np.array(box)}


def test_same_seed_gives_identical_runs_and_another_seed_differs() -> None:
    a, b, c = _run(3), _run(3), _run(4)
    for key in a:
        np.testing.assert_array_equal(a[key], b[key], err_msg=key)
    assert np.abs(a["grid"][:, 2].sum(axis=(1, 2))).max() > 1.0  # the run really squeezed the box
    assert not np.array_equal(a["box"][0], c["box"][0])
