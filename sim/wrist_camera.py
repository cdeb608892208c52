"""The simulated wrist camera (the D405 twin): RGB images of the wrist view at any size, with the same field of
view at every size, their intrinsics and the ArUco grip-width set-up that goes with them."""

from __future__ import annotations

import threading

import cv2
import mujoco
import numpy as np
import numpy.typing as npt

from farm_core.calibration.aruco_width import ArucoWidthConfig, CameraIntrinsics
from sim.models import umi
from sim.models.umi import GripperModelConfig
from sim.render_pool import RenderPool


class WristCamera:
    """Camera ``umi.WRIST_CAMERA`` of ``data``, rendered through ``renders`` while holding ``lock``."""

    def __init__(
        self, renders: RenderPool, data: mujoco.MjData, lock: threading.RLock, mechanism: GripperModelConfig
    ) -> None:
        self._renders = renders
        self._data = data
        self._lock = lock
        self._mechanism = mechanism
        self._opt = mujoco.MjvOption()
        self._opt.geomgroup[:] = 0
        for g in (0, 1, 2, umi.GRIPPER_GEOM_GROUP):
            self._opt.geomgroup[g] = 1
        self._opt.sitegroup[:] = 0

    def _render_size(self, width: int, height: int) -> tuple[int, int]:
        mc = self._mechanism
        return max(1, round(height * mc.native_width_px / mc.native_height_px)), height

    def render(self, width: int, height: int) -> npt.NDArray[np.uint8]:
        """Image HxWx3 uint8 RGB on the calling thread.

        Rendered at the D405's native aspect ratio with ``height`` rows and resized to ``width`` (like
        resizing a full 848x480 frame), so every size shows the same field of view.
        """
        rw, rh = self._render_size(width, height)
        with self._lock:
            img = self._renders.render(rw, rh, False, self._data, umi.WRIST_CAMERA, self._opt)
        if (rw, rh) != (width, height):
            img = cv2.resize(img, (width, height), interpolation=cv2.INTER_AREA)
        return np.ascontiguousarray(img, dtype=np.uint8)

    def aruco_width_config(self, width: int, height: int) -> ArucoWidthConfig:
        """The ArUco grip-width measurement set-up for :meth:`render` images of this size."""
        mc = self._mechanism
        return ArucoWidthConfig(
            intrinsics=CameraIntrinsics(*self.intrinsics(width, height)),
            marker_size_m=mc.marker_size_m,
            width_offset_m=2.0 * mc.marker_offset_m,
            marker_ids=umi.ARUCO_IDS,
            dictionary=umi.ARUCO_DICT_NAME,
        )

    def intrinsics(self, width: int, height: int) -> tuple[float, float, float, float]:
        """(fx, fy, cx, cy) in pixels of :meth:`render` images of this size."""
        rw, rh = self._render_size(width, height)
        fx, fy, _, _ = umi.camera_intrinsics(self._mechanism.camera_fovy_deg, rw, rh)
        return fx * width / rw, fy, width / 2.0 - 0.5, height / 2.0 - 0.5
