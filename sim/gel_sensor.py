"""The simulated gel pad as a tactile sensor: MuJoCo's pad contact pressed into the elastic gel model
(:mod:`sim.gel_model`), with the gel's depth camera giving the shape of what presses on it."""

from __future__ import annotations

import threading

import mujoco
import numpy as np
import numpy.typing as npt

from sim.contact import GelContact
from sim.contact_loads import ContactLoads
from sim.gel_model import GelModelConfig, gel_contact_from_height
from sim.gel_pad import (
    CELL_SIZE_M,
    FIELD_HEIGHT_M,
    FIELD_WIDTH_M,
    GRID_COLS,
    GRID_ROWS,
    IMAGE_COLS,
    IMAGE_ROWS,
    grid_from_depth,
)
from sim.models import umi
from sim.render_pool import RenderPool


def grid_from_points(
    contacts: tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]],
    R: npt.NDArray[np.float64],
    origin: npt.NDArray[np.float64],
    force: npt.NDArray[np.float64],
) -> npt.NDArray[np.float64]:
    """Fallback when nothing is visibly indented: put each contact's force in the cell under it.

    ``contacts``: (forces (n, 3), positions (n, 3)) in the world frame; ``R`` / ``origin``: the gel frame;
    ``force``: the pad force (3,) in the sensor frame, which the returned 3x24x32 grid sums to.
    """
    weights = np.zeros((GRID_ROWS, GRID_COLS))
    for f, p in zip(*contacts, strict=True):
        ps = R.T @ (p - origin)
        col = int(np.clip((ps[0] + FIELD_WIDTH_M / 2) / CELL_SIZE_M, 0, GRID_COLS - 1))
        row = int(np.clip((ps[1] + FIELD_HEIGHT_M / 2) / CELL_SIZE_M, 0, GRID_ROWS - 1))
        weights[row, col] += abs(float((R.T @ f)[2])) + 1e-12
    return grid_from_depth(weights, force)


class GelSensor:
    """The gel pad of ``data`` (site ``umi.GEL_SITE``, camera ``umi.GEL_CAMERA``), read while holding ``lock``.

    ``depth_shape``: resolution of the gel depth render (a multiple of 24x32); ``pad_thickness_m``: the
    gel's thickness above the depth camera's plane; ``gel``: the elastic gel model.
    """

    def __init__(
        self,
        data: mujoco.MjData,
        lock: threading.RLock,
        contacts: ContactLoads,
        renders: RenderPool,
        depth_shape: tuple[int, int],
        pad_thickness_m: float,
        gel: GelModelConfig,
    ) -> None:
        rows, cols = depth_shape
        if rows % GRID_ROWS or cols % GRID_COLS:
            raise ValueError(f"gel_depth_shape {depth_shape} must be a multiple of {GRID_ROWS}x{GRID_COLS}")
        model = renders.model
        self._data = data
        self._lock = lock
        self._contacts = contacts
        self._renders = renders
        self._depth_shape = depth_shape
        self._pad_thickness_m = pad_thickness_m
        self._gel = gel
        self._site = model.site(umi.GEL_SITE).id
        self._cam = model.camera(umi.GEL_CAMERA).id
        self._opt = mujoco.MjvOption()
        self._opt.geomgroup[:] = 0
        for g in (0, 1, 2):
            self._opt.geomgroup[g] = 1
        self._opt.sitegroup[:] = 0

    def rotation(self) -> npt.NDArray[np.float64]:
        """R_world_sensor 3x3 of the gel sensor frame (x image columns, y image rows, z out of the gel)."""
        with self._lock:
            return np.asarray(self._data.site_xmat[self._site].reshape(3, 3).copy(), dtype=np.float64)

    def contact(self) -> GelContact:
        """The pad's contact state, as :meth:`sim.world.SimWorld.gel_contact` promises.

        Renders the depth camera on the calling thread, and only while something touches the pad.
        """
        with self._lock:
            force = self._contacts.pad_force_n()
            if not np.any(force):  # nothing touches the pad: no need to render
                return GelContact(
                    depth_m=np.zeros((IMAGE_ROWS, IMAGE_COLS), np.float32), grid_n=np.zeros((3, GRID_ROWS, GRID_COLS))
                )
            rows, cols = self._depth_shape
            depth = self._renders.render(cols, rows, True, self._data, self._cam, self._opt)
            contacts = self._contacts.pad_contacts()
            R = self._data.site_xmat[self._site].reshape(3, 3).copy()
            origin = self._data.site_xpos[self._site].copy()
        height = (depth - self._pad_thickness_m).astype(np.float32)  # object above the gel plane
        contact = gel_contact_from_height(height, force, self._gel)
        if np.any(force) and not np.any(contact.grid_n):
            grid = grid_from_points(contacts, R, origin, force)
            contact = GelContact(depth_m=contact.depth_m, grid_n=grid, shear_m=contact.shear_m)
        return contact
