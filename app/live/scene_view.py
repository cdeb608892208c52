"""The 3D scene of the live view: the rig's scene drawn from its scene-pose source
(:class:`farm_core.rig.capabilities.ScenePoseSource`; the simulation's MuJoCo model, see
:mod:`app.live.scene`) and a frame at the commanded end-effector pose (the source's target, or else the
arm's latest pose).

A source whose poses cannot be read within ``world_lock_timeout_s`` (the simulation steps under its lock)
skips the update (counted in :attr:`SceneView.skips`).
"""

from __future__ import annotations

import contextlib
import math

import mujoco
import numpy as np
import numpy.typing as npt
import viser

from app.live.config import LiveViewConfig
from app.live.poses import T_to_wxyz_pos
from app.live.scene import MujocoScene
from farm_core.errors import FarmError
from farm_core.rig import Rig, ScenePoseSource


class SceneView:
    """The viewpoint, the grid, the rig's scene and the target frame in one server's 3D scene."""

    def __init__(self, server: viser.ViserServer, config: LiveViewConfig) -> None:
        self.server = server
        self.config = config
        cam = server.initial_camera
        cam.up = np.array(config.camera_up)
        cam.position = np.array(config.camera_position_m)
        cam.look_at = np.array(config.camera_look_at_m)
        server.scene.set_up_direction("+z")
        server.scene.add_grid(
            "/grid", width=0.6, height=0.6, cell_size=0.05, position=(config.camera_look_at_m[0], 0.0, 0.0005)
        )
        self._target_frame = server.scene.add_frame("/target", axes_length=0.05, axes_radius=0.002)
        self._scene: MujocoScene | None = None
        self._source: ScenePoseSource | None = None
        #: updates skipped because the source's poses could not be read in time
        self.skips = 0

    def update(self, rig: Rig | None) -> None:
        """Move the scene and the target frame to ``rig``'s poses now (its scene drawn first if it is new)."""
        if rig is None:
            return
        target: npt.NDArray[np.float64] | None = None
        source = rig.scene
        if source is not None:
            scene = self._scene_of(source)
            poses = source.read_scene_poses(self.config.world_lock_timeout_s)
            if poses is None:
                self.skips += 1
                return
            if scene is not None:
                scene.update(poses.positions_m, poses.wxyz)
            target = poses.target
        elif rig.arm is not None and rig.arm.connected:
            with contextlib.suppress(FarmError):
                target = np.asarray(rig.arm.read_latest(self.config.max_sample_age_s).T_base_ee)
        if target is None or not np.all(np.isfinite(target)):
            return
        wxyz, pos = T_to_wxyz_pos(target)
        if not math.isclose(float(np.linalg.norm(wxyz)), 1.0, abs_tol=1e-3):
            return
        self._target_frame.wxyz, self._target_frame.position = wxyz, pos

    def _scene_of(self, source: ScenePoseSource) -> MujocoScene | None:
        """The drawn scene of ``source`` (the one drawn before is removed first; None: a model not drawn)."""
        if self._source is source:
            return self._scene
        if self._scene is not None:
            self._scene.remove()
            self._scene = None
        self._source = source
        model = source.scene_model
        if isinstance(model, mujoco.MjModel):
            # built from the (constant) model with data of its own: the simulation keeps running
            self._scene = MujocoScene(self.server, model, None, self.config.scene)
        return self._scene
