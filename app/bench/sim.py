"""Simulated rig speed: physics and sensor real-time factors, wrist render times.

A scripted pick (approach a box, close, lift, open) runs with a 25 Hz command loop. ``realtime_factor_physics``
steps physics only; ``realtime_factor_sensors`` also publishes the wrist camera at 96x96 (30 Hz), the
tactile ground-truth grid (25 Hz, gel depth render), pose (120 Hz), gripper (50 Hz) and arm (100 Hz).
Factors are sim seconds per wall second; the ``*_cpu`` twins divide by this process's CPU time instead, which
stays meaningful when other jobs share the machine (``load_average_1min``).
"""

from __future__ import annotations

import argparse
import os
import time
from typing import Any

import numpy as np

from app.cli.output import progress

CONTROL_DT_S = 0.04


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--duration", type=float, default=6.0, help="sim seconds per real-time-factor run")
    parser.add_argument("--renders", type=int, default=60, help="frames per render timing")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--gripper-profile-velocity",
        type=float,
        default=None,
        metavar="TICKS_S",
        help="the simulated XL430's Profile Velocity in ticks/s (0: none; default: WorldConfig's)",
    )


def _scene() -> Any:
    from sim.models import SceneFragment

    return SceneFragment(
        name="bench",
        worldbody='<body name="bench_box" pos="0.45 0 0.02"><freejoint/>'
        '<geom type="box" size="0.015 0.015 0.02" mass="0.05" rgba="0.2 0.5 0.8 1"/></body>',
    )


def _script(world: Any, t_s: float, home: np.ndarray) -> None:
    """Cycle every 4 s: descend over the box, close, lift, open."""
    phase = t_s % 4.0
    T = home.copy()
    if phase < 1.0:
        T[2, 3] = 0.25 - 0.235 * phase
    elif phase < 2.0:
        T[2, 3] = 0.015
    elif phase < 3.0:
        T[2, 3] = 0.015 + 0.135 * (phase - 2.0)
    else:
        T[2, 3] = 0.15
    world.set_ee_target(T)
    world.set_gripper_goal_ticks(3800 if 1.2 <= phase < 3.2 else 0)


def _world_config(profile_ticks_s: float | None) -> Any:
    from sim.world_config import WorldConfig

    return WorldConfig() if profile_ticks_s is None else WorldConfig(gripper_profile_velocity_ticks_s=profile_ticks_s)


def _run_factor(
    duration_s: float,
    seed: int,
    sensors: bool,
    step_hooks: bool = False,
    tactile_image: bool = False,
    profile_ticks_s: float | None = None,
) -> tuple[float, float]:
    """(sim seconds per wall second, sim seconds per CPU second of this process) of the scripted pick.

    ``step_hooks`` adds a per-step hook reading the pad force (as a task does), ``tactile_image`` renders
    GelSight images with sim.tactile's renderer. The CPU figure includes the renderer's threads and does
    not depend on how busy the machine is."""
    from sim.devices import SimArm, SimCamera, SimGripper, SimPose, SimTactile
    from sim.rig import default_tactile_renderer
    from sim.world import SimWorld

    world = SimWorld(_world_config(profile_ticks_s), fragments=[_scene()])
    world.reset(seed)
    if step_hooks:

        def read_pad(w: SimWorld) -> None:
            w.pad_force_n()

        world.add_post_step_hook(read_pad)
    devices: list[Any] = []
    if sensors:
        renderer = default_tactile_renderer() if tactile_image else None
        devices = [
            SimCamera("cam", world, 96, 96),
            SimTactile("gel", world, renderer=renderer),
            SimPose("pose", world),
            SimGripper("gripper", world),
            SimArm("arm", world),
        ]
        for d in devices:
            d.connect()
        world.step_for(0.1)  # renderers created outside the timing
        world.reset(seed)
    home = world.ee_pose()
    c0 = time.process_time()
    t0 = time.perf_counter()
    t_s = 0.0
    while t_s < duration_s:
        _script(world, t_s, home)
        world.step_for(CONTROL_DT_S)
        t_s += CONTROL_DT_S
    wall = time.perf_counter() - t0
    cpu = time.process_time() - c0
    for d in devices:
        d.disconnect()
    world.close()
    return t_s / wall, t_s / max(cpu, 1e-9)


def _render_ms(width: int, height: int, n: int) -> float:
    from sim.world import SimWorld

    world = SimWorld()
    world.render_wrist(width, height)
    t0 = time.perf_counter()
    for _ in range(n):
        world.render_wrist(width, height)
    ms = (time.perf_counter() - t0) / n * 1e3
    world.close()
    return ms


def _gel_ms(n: int) -> float:
    """Time of one ground-truth tactile frame (gel depth render + gel model) while squeezing a box."""
    from sim.models import SceneFragment
    from sim.world import SimWorld

    probe = SceneFragment(
        name="gelbench",
        worldbody='<body name="gelbench_box" pos="0.45 0 0.2634"><geom type="box" size="0.004 0.006 0.005"/></body>',
    )
    world = SimWorld(fragments=[probe])
    world.set_gripper_goal_ticks(3900)
    world.step_for(0.5)
    if not np.any(world.gel_contact().grid_n):
        raise RuntimeError("bench sim: the gel probe box is not squeezed; check the gripper geometry")
    t0 = time.perf_counter()
    for _ in range(n):
        world.gel_contact()
    ms = (time.perf_counter() - t0) / n * 1e3
    world.close()
    return ms


def run(args: argparse.Namespace) -> dict[str, Any]:
    os.environ.setdefault("MUJOCO_GL", "egl")
    progress(f"bench sim: physics only, {args.duration:.1f} sim s")
    profile = args.gripper_profile_velocity
    physics, physics_cpu = _run_factor(args.duration, args.seed, sensors=False, profile_ticks_s=profile)
    progress(f"bench sim: physics + sensors, {args.duration:.1f} sim s")
    sensors, sensors_cpu = _run_factor(args.duration, args.seed, sensors=True, profile_ticks_s=profile)
    progress("bench sim: physics with a per-step hook")
    hooks, _ = _run_factor(args.duration, args.seed, sensors=False, step_hooks=True, profile_ticks_s=profile)
    from sim.rig import default_tactile_renderer

    with_image: float | None = None
    if default_tactile_renderer() is not None:
        progress("bench sim: physics + sensors + GelSight image renderer")
        with_image, _ = _run_factor(
            min(args.duration, 2.0), args.seed, sensors=True, tactile_image=True, profile_ticks_s=profile
        )
    progress("bench sim: render timings")
    return {
        "realtime_factor_physics": round(physics, 2),
        "realtime_factor_sensors": round(sensors, 2),
        "realtime_factor_physics_cpu": round(physics_cpu, 2),
        "realtime_factor_sensors_cpu": round(sensors_cpu, 2),
        "realtime_factor_physics_step_hooks": round(hooks, 2),
        "realtime_factor_sensors_tactile_image": None if with_image is None else round(with_image, 2),
        "render_ms_96": round(_render_ms(96, 96, args.renders), 3),
        "render_ms_848x480": round(_render_ms(848, 480, max(5, args.renders // 3)), 3),
        "gel_grid_ms": round(_gel_ms(args.renders), 3),
        "duration_sim_s": args.duration,
        "gripper_profile_velocity_ticks_s": _world_config(profile).gripper_profile_velocity_ticks_s,
        "timestep_s": 0.002,
        "cpu_count": os.cpu_count(),
        "load_average_1min": round(os.getloadavg()[0], 2),
        "targets": {"realtime_factor_physics": 10.0, "realtime_factor_sensors": 2.0},
    }
