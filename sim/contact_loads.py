"""The contact loads on the simulated gripper: the external wrench and the force on the gel pad.

:class:`ContactLoads` reads MuJoCo's contacts of the current step; its callers hold the world lock.
"""

from __future__ import annotations

from typing import Any

import mujoco
import numpy as np
import numpy.typing as npt

from sim.models import umi

_ELLIPTIC = int(mujoco.mjtCone.mjCONE_ELLIPTIC)


def torque_magnitude_nm(wrench: npt.NDArray[np.float64]) -> float:
    """|torque| (N m) of a wrench (6,) = (force, torque); written out, cheaper than np.linalg.norm for 3."""
    return float(np.sqrt(wrench[3] * wrench[3] + wrench[4] * wrench[4] + wrench[5] * wrench[5]))


def subtree_geoms(model: mujoco.MjModel, body: int) -> npt.NDArray[np.bool_]:
    """Mask (ngeom,) of the geoms on ``body`` and the bodies below it."""
    m = model
    in_tree = np.zeros(m.nbody, dtype=bool)
    for b in range(m.nbody):
        a = b
        while a > 0 and a != body:
            a = int(m.body_parentid[a])
        in_tree[b] = a == body
    return np.asarray(in_tree[m.geom_bodyid], dtype=bool)


class ContactLoads:
    """The loads that this step's contacts put on the gripper (body ``umi.GRIPPER_BODY`` and its subtree) and
    on its gel pad (geom ``umi.PAD_GEOM``, in the sensor frame of site ``umi.GEL_SITE``)."""

    def __init__(self, model: mujoco.MjModel, data: mujoco.MjData) -> None:
        self._model = model
        self._data = data
        self._gripper_body = model.body(umi.GRIPPER_BODY).id
        self._pad_geom = model.geom(umi.PAD_GEOM).id
        self._gel_site = model.site(umi.GEL_SITE).id
        self._gripper_geom_set = frozenset(np.flatnonzero(subtree_geoms(model, self._gripper_body)).tolist())
        self._force_buf = np.zeros(6)

    def _contact_forces_world(self, idx: npt.NDArray[np.intp], con: Any) -> npt.NDArray[np.float64]:
        """Forces (n, 3), world frame, that geom2 of each contact in ``idx`` receives from geom1 (``con``:
        the caller's view of ``data.contact``, taken once)."""
        d = self._data
        n = len(idx)
        local = np.zeros((n, 3))
        if int(self._model.opt.cone) == _ELLIPTIC:
            # elliptic cones: efc_force holds the contact-frame force (normal, tangent1, tangent2) directly
            adr = np.asarray(con.efc_address[idx], dtype=np.intp)
            dim = np.asarray(con.dim[idx])
            ok = adr >= 0
            efc = d.efc_force
            local[ok, 0] = efc[adr[ok]]
            tan = ok & (dim >= 3)
            local[tan, 1] = efc[adr[tan] + 1]
            local[tan, 2] = efc[adr[tan] + 2]
        else:
            for k, i in enumerate(idx):
                mujoco.mj_contactForce(self._model, d, int(i), self._force_buf)
                local[k] = self._force_buf[:3]
        frames = np.asarray(con.frame[idx], dtype=np.float64).reshape(n, 3, 3)
        return np.asarray(np.einsum("nij,ni->nj", frames, local), dtype=np.float64)

    def loads(self, point_w: npt.ArrayLike | None = None) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
        """(pad force (3,) in the sensor frame with fz < 0 pressing, external wrench (6,) on the gripper in the
        world frame about ``point_w`` (default the TCP)) from one pass over the contacts (N, N m)."""
        # a loop over plain floats: with the few contacts a grasp has, each numpy call here costs more than
        # the arithmetic it does, and this runs every physics step
        d = self._data
        ncon = int(d.ncon)
        if ncon == 0:
            return np.zeros(3), np.zeros(6)
        con = d.contact  # each d.contact access builds a view: take it once
        g1s, g2s = con.geom1.tolist(), con.geom2.tolist()
        in_gripper, pad_geom = self._gripper_geom_set, self._pad_geom
        frames: list[list[float]] | None = None
        pos: list[list[float]] = []
        buf = self._force_buf
        m = self._model
        px = py = pz = 0.0  # pad force, world frame
        fx = fy = fz = tx = ty = tz = 0.0  # external wrench on the gripper, world frame
        ox = oy = oz = 0.0
        for i in range(ncon):
            g1, g2 = g1s[i], g2s[i]
            in1, in2 = g1 in in_gripper, g2 in in_gripper
            pad1, pad2 = g1 == pad_geom, g2 == pad_geom
            # the pad's contacts include those with the gripper's own geoms, which the wrench leaves out
            if in1 == in2 and not (pad1 or pad2):
                continue
            if frames is None:
                frames, pos = con.frame.tolist(), con.pos.tolist()
                origin = d.xpos[self._gripper_body] if point_w is None else np.asarray(point_w, dtype=np.float64)
                ox, oy, oz = (float(v) for v in origin)
            mujoco.mj_contactForce(m, d, i, buf)  # contact frame: normal, tangent 1, tangent 2
            n, t1, t2 = float(buf[0]), float(buf[1]), float(buf[2])
            fr = frames[i]
            # on geom2, from geom1, world frame (the frame's rows are the contact axes)
            wx = fr[0] * n + fr[3] * t1 + fr[6] * t2
            wy = fr[1] * n + fr[4] * t1 + fr[7] * t2
            wz = fr[2] * n + fr[5] * t1 + fr[8] * t2
            if pad1 or pad2:
                sign = -1.0 if pad1 else 1.0
                px, py, pz = px + sign * wx, py + sign * wy, pz + sign * wz
            if in1 != in2:
                sign = -1.0 if in1 else 1.0
                ex, ey, ez = sign * wx, sign * wy, sign * wz
                rx, ry, rz = pos[i][0] - ox, pos[i][1] - oy, pos[i][2] - oz
                fx, fy, fz = fx + ex, fy + ey, fz + ez
                tx, ty, tz = tx + ry * ez - rz * ey, ty + rz * ex - rx * ez, tz + rx * ey - ry * ex
        pad = np.asarray(d.site_xmat[self._gel_site].reshape(3, 3).T @ np.array([px, py, pz]), dtype=np.float64)
        return pad, np.array([fx, fy, fz, tx, ty, tz])

    def pad_contacts(self) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
        """(forces on the pad (n, 3), contact positions (n, 3)), world frame, of the contacts touching the pad."""
        d = self._data
        if d.ncon == 0:
            return np.zeros((0, 3)), np.zeros((0, 3))
        con = d.contact  # each d.contact access builds a view: take it once
        g1 = con.geom1
        idx = np.flatnonzero((g1 == self._pad_geom) | (con.geom2 == self._pad_geom))
        if len(idx) == 0:
            return np.zeros((0, 3)), np.zeros((0, 3))
        f = self._contact_forces_world(idx, con)
        f[g1[idx] == self._pad_geom] *= -1.0
        return f, np.array(con.pos[idx], dtype=np.float64).reshape(-1, 3)

    def pad_force_n(self) -> npt.NDArray[np.float64]:
        """Total contact force (3,) on the gel pad this step, sensor frame, FEATS sign (fz < 0 pressing)."""
        R = self._data.site_xmat[self._gel_site].reshape(3, 3)
        forces, _ = self.pad_contacts()
        return np.asarray(R.T @ forces.sum(axis=0), dtype=np.float64)
