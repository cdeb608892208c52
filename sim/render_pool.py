"""The simulated world's MuJoCo renderers, kept by image size, safe to use from whichever thread steps.

A GL context can be current on one thread at a time, so :class:`RenderPool` releases it after every render
(:func:`release_gl`); its caller renders under the world lock, so no two threads render at once.
"""

from __future__ import annotations

import contextlib
import os
from typing import Any

import mujoco
import numpy as np
import numpy.typing as npt


def release_gl() -> None:
    """Detach the calling thread from its current GL context (EGL), so another thread may use it next."""
    try:
        from mujoco import egl  # only the EGL backend needs (and offers) this
        from OpenGL import EGL
    except Exception:  # other backends: nothing to release
        return
    if getattr(egl, "EGL_DISPLAY", None) is not None:
        EGL.eglMakeCurrent(egl.EGL_DISPLAY, EGL.EGL_NO_SURFACE, EGL.EGL_NO_SURFACE, EGL.EGL_NO_CONTEXT)


class RenderPool:
    """The world's MuJoCo renderers, by (width, height, depth).

    A GL context can be current on one thread only, so every render runs under the world lock and
    releases the context afterwards (:func:`release_gl`): any thread that steps the world may render.
    """

    def __init__(self, model: mujoco.MjModel) -> None:
        self.model = model
        self._pool: dict[tuple[int, int, bool], mujoco.Renderer] = {}
        self._egl = os.environ.get("MUJOCO_GL", "").lower() == "egl"

    def render(
        self, width: int, height: int, depth: bool, data: mujoco.MjData, camera: int | str, opt: mujoco.MjvOption
    ) -> npt.NDArray[Any]:
        """Render ``camera`` of ``data`` at ``width`` x ``height`` (a depth image in m with ``depth``)."""
        key = (width, height, depth)
        r = self._pool.get(key)
        try:
            if r is None:
                r = mujoco.Renderer(self.model, height=height, width=width)
                if depth:
                    r.enable_depth_rendering()
                    r.scene.flags[mujoco.mjtRndFlag.mjRND_SKYBOX] = 0
                self._pool[key] = r
            r.update_scene(data, camera=camera, scene_option=opt)
            return np.asarray(r.render())
        finally:
            if self._egl:
                release_gl()

    def close(self) -> None:
        """Free every renderer (the next render makes a new one)."""
        pool, self._pool = self._pool, {}
        for r in pool.values():
            with contextlib.suppress(Exception):
                r.close()
