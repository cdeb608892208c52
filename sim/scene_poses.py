"""The simulated world as a :class:`farm_core.rig.capabilities.ScenePoseSource`: the MuJoCo model and its
body poses, read under the world's step lock (waited for at most the caller's timeout, so a view never
holds up the physics)."""

from __future__ import annotations

import mujoco
import numpy as np

from farm_core.rig.capabilities import ScenePoses
from sim.world import SimWorld


class SimScenePoses:
    """Body poses (``data.xpos`` / ``data.xquat``, world frame) and the end-effector target of ``world``."""

    def __init__(self, world: SimWorld) -> None:
        self.world = world

    @property
    def scene_model(self) -> mujoco.MjModel:
        """The world's (constant) MuJoCo model; body i of it is row i of the poses."""
        return self.world.model

    def read_scene_poses(self, timeout_s: float) -> ScenePoses | None:
        world = self.world
        if not world.lock.acquire(timeout=timeout_s):
            return None
        try:
            return ScenePoses(np.array(world.data.xpos), np.array(world.data.xquat), np.array(world.ee_target()))
        finally:
            world.lock.release()
