"""Contract cases for the simulated devices: each on its own fresh SimWorld, stepped synchronously."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from sim.devices import SimArm, SimCamera, SimGripper, SimPose, SimTactile
from sim.world import SimWorld
from tests.contract.harness import DeviceCase, Harness


def _make(build: Callable[[SimWorld], Any], period_s: float, kind: str) -> Callable[[], Harness]:
    def make() -> Harness:
        world = SimWorld()
        device = build(world)
        provoke = None
        if kind == "arm":

            def provoke() -> None:
                # drive the fingertips 4 cm into the table: the contact force trips the reflex
                T = world.ee_pose()
                T[2, 3] = -0.04
                device.send_target(T)
                world.step_for(1.5)

        return Harness(
            device=device,
            advance=lambda dt: world.step_for(dt),
            stall=lambda dt: world.step_for(dt, publish=False),
            close=world.close,
            sample_period_s=period_s,
            provoke_error=provoke,
            position_tolerance_ticks=40,
        )

    return make


CASES = [
    DeviceCase("sim-camera", "camera", _make(lambda w: SimCamera("cam", w, 128, 72), 1 / 30, "camera")),
    DeviceCase("sim-tactile", "tactile", _make(lambda w: SimTactile("gel", w), 1 / 25, "tactile")),
    DeviceCase("sim-pose", "pose", _make(lambda w: SimPose("pose", w), 1 / 120, "pose")),
    DeviceCase("sim-gripper", "gripper", _make(lambda w: SimGripper("gripper", w), 1 / 50, "gripper")),
    DeviceCase("sim-arm", "arm", _make(lambda w: SimArm("arm", w), 1 / 100, "arm")),
]

__all__ = ["CASES", "np"]
