"""Physics helpers the tasks build on, working directly on MuJoCo's ``MjModel``/``MjData``.

Contact forces are read with ``mj_contactForce`` (contact frame: first axis = normal, pointing from
``geom1`` to ``geom2``); world-frame forces are obtained by rotating with the contact frame. Forces are in
N, torques in N m, positions in m, all in the world frame unless a name says otherwise.
"""

from __future__ import annotations

from collections.abc import Collection, Iterable

import mujoco
import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]


def _named_id(model: mujoco.MjModel, kind: mujoco.mjtObj, what: str, name: str) -> int:
    i = int(mujoco.mj_name2id(model, kind, name))
    if i < 0:
        raise KeyError(f"{what} '{name}' is not in the model")
    return i


def body_id(model: mujoco.MjModel, name: str) -> int:
    """Id of body ``name``; raises KeyError naming the body when it is missing."""
    return _named_id(model, mujoco.mjtObj.mjOBJ_BODY, "body", name)


def geom_id(model: mujoco.MjModel, name: str) -> int:
    """Id of geom ``name``; raises KeyError naming the geom when it is missing."""
    return _named_id(model, mujoco.mjtObj.mjOBJ_GEOM, "geom", name)


def joint_id(model: mujoco.MjModel, name: str) -> int:
    """Id of joint ``name``; raises KeyError naming the joint when it is missing."""
    return _named_id(model, mujoco.mjtObj.mjOBJ_JOINT, "joint", name)


def site_id(model: mujoco.MjModel, name: str) -> int:
    """Id of site ``name``; raises KeyError naming the site when it is missing."""
    return _named_id(model, mujoco.mjtObj.mjOBJ_SITE, "site", name)


def subtree_bodies(model: mujoco.MjModel, root: int) -> frozenset[int]:
    """The body ``root`` and all its descendants."""
    out = {root}
    for b in range(root + 1, model.nbody):
        if int(model.body_parentid[b]) in out:
            out.add(b)
    return frozenset(out)


def bodies_geoms(model: mujoco.MjModel, bodies: Iterable[int]) -> frozenset[int]:
    """All geoms attached to the given bodies."""
    bs = set(bodies)
    return frozenset(g for g in range(model.ngeom) if int(model.geom_bodyid[g]) in bs)


def contacts_on(
    data: mujoco.MjData, geoms_a: Collection[int], geoms_b: Collection[int] | None = None
) -> list[tuple[int, float]]:
    """The active contacts between ``geoms_a`` and ``geoms_b`` (None: any geom outside ``geoms_a``), in
    MuJoCo's order, as (contact index, sign): -1 where ``geoms_a`` holds ``geom1`` (it receives the reaction
    of the force :func:`mujoco.mj_contactForce` reports on ``geom2``), +1 where it holds ``geom2``."""
    if data.ncon == 0:
        return []
    con = data.contact  # each data.contact / data.contact[i] access builds a view: read the ids once
    out: list[tuple[int, float]] = []
    for i, (g1, g2) in enumerate(zip(con.geom1.tolist(), con.geom2.tolist(), strict=True)):
        if g1 in geoms_a and (geoms_b is None or g2 in geoms_b) and g2 not in geoms_a:
            out.append((i, -1.0))
        elif g2 in geoms_a and (geoms_b is None or g1 in geoms_b) and g1 not in geoms_a:
            out.append((i, 1.0))
    return out


def cross3(a: FloatArray, b: FloatArray) -> FloatArray:
    """Cross product of two 3-vectors (much faster than ``np.cross`` for single vectors)."""
    return np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]], dtype=np.float64)


def wrench_on(
    model: mujoco.MjModel,
    data: mujoco.MjData,
    geoms_a: Collection[int],
    point_w: FloatArray,
    geoms_b: Collection[int] | None = None,
) -> FloatArray:
    """External contact wrench (6,) = (force N, torque N m about ``point_w``) on ``geoms_a`` from ``geoms_b``."""
    force = np.zeros(3)
    torque = np.zeros(3)
    pairs = contacts_on(data, geoms_a, geoms_b)
    if not pairs:
        return np.zeros(6)
    con = data.contact
    f6 = np.zeros(6)
    for i, sign in pairs:
        mujoco.mj_contactForce(model, data, i, f6)
        f = sign * (con.frame[i].reshape(3, 3).T @ f6[:3])
        force += f
        torque += cross3(np.asarray(con.pos[i]) - point_w, f)
    return np.concatenate([force, torque])


def in_contact(data: mujoco.MjData, geoms_a: Collection[int], geoms_b: Collection[int]) -> bool:
    """True when any active contact pairs a geom of ``geoms_a`` with one of ``geoms_b``."""
    if data.ncon == 0:
        return False
    con = data.contact
    for g1, g2 in zip(con.geom1.tolist(), con.geom2.tolist(), strict=True):
        if (g1 in geoms_a and g2 in geoms_b) or (g2 in geoms_a and g1 in geoms_b):
            return True
    return False


def tilt_rad(R: FloatArray) -> float:
    """Angle (rad) between a body's z axis (third column of ``R``) and the world z axis."""
    return float(np.arccos(np.clip(R[2, 2], -1.0, 1.0)))


def yaw_rad(R: FloatArray) -> float:
    """Heading (rad) of a body's x axis projected on the world xy plane."""
    return float(np.arctan2(R[1, 0], R[0, 0]))


def rot_z(angle_rad: float) -> FloatArray:
    """3x3 rotation about world z."""
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def quat_from_matrix(R: FloatArray) -> FloatArray:
    """MuJoCo (w, x, y, z) quaternion of a 3x3 rotation."""
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, np.ascontiguousarray(R, dtype=np.float64).reshape(9))
    return q


def set_free_pose(model: mujoco.MjModel, data: mujoco.MjData, joint: int, pos: FloatArray, R: FloatArray) -> None:
    """Place a free joint's body at ``pos`` with orientation ``R`` and zero velocity."""
    qa = int(model.jnt_qposadr[joint])
    va = int(model.jnt_dofadr[joint])
    data.qpos[qa : qa + 3] = pos
    data.qpos[qa + 3 : qa + 7] = quat_from_matrix(R)
    data.qvel[va : va + 6] = 0.0
