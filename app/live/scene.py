"""The MuJoCo model drawn in viser: one frame per moving body, its visible geoms as meshes, poses updated live.

What is drawn: every geom of a visible colour (alpha > ``min_alpha``) except the room around the rig
(planes whose normal does not point up: walls and ceiling, which would hide the scene from any outside
viewpoint). Upward planes (the table) are drawn as a thin slab of at most ``plane_max_half_size_m``.
Colours: the geom's rgba, or its material's; a textured material gets its texture's mean colour, except
flat textured boxes (the ArUco markers), which are drawn as textured quads so that they look like markers.
Static bodies (the world) are drawn once; :meth:`MujocoScene.update` moves the others and sends a pose only
when it changed by more than ``min_move_m`` / ``min_turn_rad``.
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass
from typing import Any

import mujoco
import numpy as np
import numpy.typing as npt
import trimesh
import trimesh.visual
import viser
from PIL import Image

_G = mujoco.mjtGeom


@dataclass(frozen=True)
class SceneConfig:
    """What :class:`MujocoScene` draws and how often it resends poses (see the module docstring)."""

    root: str = "/sim"
    min_alpha: float = 0.01
    plane_max_half_size_m: float = 0.75
    plane_thickness_m: float = 0.004
    #: a textured box thinner than this (m) is drawn as a textured quad on its +z face
    flat_box_max_thickness_m: float = 2e-3
    min_move_m: float = 1e-4
    min_turn_rad: float = 1e-3


@dataclass
class _BodyFrame:
    body_id: int
    handle: Any
    last_pos: npt.NDArray[np.float64] | None = None
    last_quat: npt.NDArray[np.float64] | None = None


def _texture_rgb(model: mujoco.MjModel, tex: int) -> npt.NDArray[np.uint8] | None:
    """Texture ``tex`` as HxWx3 uint8 RGB (first face of a cube texture), or None for other layouts."""
    w, h, nc = int(model.tex_width[tex]), int(model.tex_height[tex]), int(model.tex_nchannel[tex])
    if nc not in (3, 4) or w <= 0 or h <= 0:
        return None
    adr = int(model.tex_adr[tex])
    data = np.asarray(model.tex_data[adr : adr + w * h * nc], dtype=np.uint8)
    if data.size != w * h * nc:
        return None
    return data.reshape(h, w, nc)[:, :, :3]


def _material_texture(model: mujoco.MjModel, mat: int) -> int:
    """The 2D/RGB texture id of material ``mat`` or -1."""
    ids = np.asarray(model.mat_texid[mat]).reshape(-1)
    for t in ids:
        if int(t) >= 0:
            return int(t)
    return -1


def geom_color(model: mujoco.MjModel, g: int) -> tuple[tuple[int, int, int], float]:
    """Display colour (RGB 0..255) and alpha of geom ``g``: its rgba, else its material's (tinted by the
    mean colour of the material's texture)."""
    rgba = np.array(model.geom_rgba[g], dtype=np.float64)
    mat = int(model.geom_matid[g])
    if mat >= 0 and np.allclose(rgba, [0.5, 0.5, 0.5, 1.0]):
        rgba = np.array(model.mat_rgba[mat], dtype=np.float64)
        tex = _material_texture(model, mat)
        if tex >= 0:
            img = _texture_rgb(model, tex)
            if img is not None:
                rgba[:3] = rgba[:3] * img.reshape(-1, 3).mean(axis=0) / 255.0
    rgb = tuple(round(255 * float(np.clip(c, 0.0, 1.0))) for c in rgba[:3])
    return (rgb[0], rgb[1], rgb[2]), float(rgba[3])


def _plane_points_up(model: mujoco.MjModel, data: mujoco.MjData, g: int) -> bool:
    z_axis = np.asarray(data.geom_xmat[g]).reshape(3, 3)[:, 2]
    return bool(z_axis[2] > 0.9)


def geom_mesh(model: mujoco.MjModel, g: int, config: SceneConfig | None = None) -> trimesh.Trimesh | None:
    """A trimesh of geom ``g`` in the geom's own frame (m), or None for types not drawn (height fields)."""
    cfg = config or SceneConfig()
    t = int(model.geom_type[g])
    size = np.asarray(model.geom_size[g], dtype=np.float64)
    if t == _G.mjGEOM_BOX:
        return trimesh.creation.box(extents=2.0 * size[:3])
    if t == _G.mjGEOM_SPHERE:
        return trimesh.creation.icosphere(subdivisions=2, radius=float(size[0]))
    if t == _G.mjGEOM_ELLIPSOID:
        m = trimesh.creation.icosphere(subdivisions=2, radius=1.0)
        m.apply_scale(size[:3])
        return m
    if t == _G.mjGEOM_CAPSULE:
        return trimesh.creation.capsule(height=2.0 * float(size[1]), radius=float(size[0]), count=[12, 12])
    if t == _G.mjGEOM_CYLINDER:
        return trimesh.creation.cylinder(radius=float(size[0]), height=2.0 * float(size[1]), sections=24)
    if t == _G.mjGEOM_PLANE:
        lim = cfg.plane_max_half_size_m
        sx = min(float(size[0]) or lim, lim)
        sy = min(float(size[1]) or lim, lim)
        m = trimesh.creation.box(extents=(2 * sx, 2 * sy, cfg.plane_thickness_m))
        m.apply_translation((0.0, 0.0, -cfg.plane_thickness_m / 2))
        return m
    if t == _G.mjGEOM_MESH:
        mid = int(model.geom_dataid[g])
        v0, nv = int(model.mesh_vertadr[mid]), int(model.mesh_vertnum[mid])
        f0, nf = int(model.mesh_faceadr[mid]), int(model.mesh_facenum[mid])
        return trimesh.Trimesh(
            model.mesh_vert[v0 : v0 + nv].astype(np.float64), model.mesh_face[f0 : f0 + nf].copy(), process=False
        )
    return None


def _textured_quad(half_x: float, half_y: float, z: float, texture: npt.NDArray[np.uint8]) -> trimesh.Trimesh:
    """A quad at height ``z`` facing +z (both sides), its texture as MuJoCo maps a 2D texture onto a box face."""
    v = np.array([[-half_x, -half_y, z], [half_x, -half_y, z], [half_x, half_y, z], [-half_x, half_y, z]])
    faces = np.array([[0, 1, 2], [0, 2, 3], [0, 2, 1], [0, 3, 2]])
    uv = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])
    material = trimesh.visual.material.SimpleMaterial(image=Image.fromarray(texture))
    return trimesh.Trimesh(v, faces, visual=trimesh.visual.TextureVisuals(uv=uv, material=material), process=False)


class MujocoScene:
    """Mirror of a MuJoCo model under ``config.root`` in a viser scene (see the module docstring)."""

    def __init__(
        self,
        server: viser.ViserServer,
        model: mujoco.MjModel,
        data: mujoco.MjData | None = None,
        config: SceneConfig | None = None,
    ) -> None:
        self.model = model
        self.config = config or SceneConfig()
        self._bodies: list[_BodyFrame] = []
        self._handles: list[Any] = []
        #: names of the scene nodes drawn (for tests and people reading logs)
        self.geom_nodes: dict[int, str] = {}
        if data is None:
            data = mujoco.MjData(model)
            mujoco.mj_forward(model, data)
        self._build(server, model, data)

    def _build(self, server: viser.ViserServer, model: mujoco.MjModel, data: mujoco.MjData) -> None:
        cfg = self.config
        scene = server.scene
        geoms_of: dict[int, list[int]] = {}
        for g in range(model.ngeom):
            geoms_of.setdefault(int(model.geom_bodyid[g]), []).append(g)
        for b, geoms in sorted(geoms_of.items()):
            visible = [
                g
                for g in geoms
                if geom_color(model, g)[1] > cfg.min_alpha
                and (int(model.geom_type[g]) != _G.mjGEOM_PLANE or _plane_points_up(model, data, g))
            ]
            if not visible:
                continue
            body_name = model.body(b).name or f"body{b}"
            frame = scene.add_frame(
                f"{cfg.root}/{body_name}",
                show_axes=False,
                position=np.array(data.xpos[b], dtype=np.float64),
                wxyz=np.array(data.xquat[b], dtype=np.float64),
            )
            self._handles.append(frame)
            if b != 0 and (int(model.body_weldid[b]) != 0 or int(model.body_mocapid[b]) >= 0):
                self._bodies.append(_BodyFrame(b, frame))
            for g in visible:
                self._add_geom(scene, model, body_name, g)

    def _add_geom(self, scene: Any, model: mujoco.MjModel, body_name: str, g: int) -> None:
        cfg = self.config
        name = f"{cfg.root}/{body_name}/{model.geom(g).name or f'geom{g}'}"
        pos = np.array(model.geom_pos[g], dtype=np.float64)
        quat = np.array(model.geom_quat[g], dtype=np.float64)
        mat = int(model.geom_matid[g])
        tex = _material_texture(model, mat) if mat >= 0 else -1
        size = model.geom_size[g]
        if tex >= 0 and int(model.geom_type[g]) == _G.mjGEOM_BOX and 2 * float(size[2]) < cfg.flat_box_max_thickness_m:
            img = _texture_rgb(model, tex)
            if img is not None:
                quad = _textured_quad(float(size[0]), float(size[1]), float(size[2]) + 1e-5, img)
                self._handles.append(scene.add_mesh_trimesh(name, quad, position=pos, wxyz=quat))
                self.geom_nodes[g] = name
                return
        mesh = geom_mesh(model, g, cfg)
        if mesh is None:
            return
        rgb, alpha = geom_color(model, g)
        handle = scene.add_mesh_simple(
            name,
            vertices=np.asarray(mesh.vertices, dtype=np.float32),
            faces=np.asarray(mesh.faces, dtype=np.uint32),
            color=rgb,
            opacity=alpha if alpha < 0.99 else None,
            position=pos,
            wxyz=quat,
            cast_shadow=False,
            receive_shadow=False,
        )
        self._handles.append(handle)
        self.geom_nodes[g] = name

    def remove(self) -> None:
        """Take every node of this model out of the viser scene (another model is shown next)."""
        for h in reversed(self._handles):
            with contextlib.suppress(Exception):
                h.remove()
        self._handles.clear()
        self._bodies.clear()
        self.geom_nodes.clear()

    @property
    def moving_bodies(self) -> list[int]:
        """Ids of the bodies whose frames :meth:`update` moves."""
        return [bf.body_id for bf in self._bodies]

    def update(self, xpos: npt.NDArray[np.float64], xquat: npt.NDArray[np.float64]) -> int:
        """Move every moving body frame to ``xpos`` (nbody x 3, m) / ``xquat`` (nbody x 4, wxyz), world
        frame; returns how many frames were sent (unchanged ones are not)."""
        cfg = self.config
        sent = 0
        for bf in self._bodies:
            p = np.array(xpos[bf.body_id], dtype=np.float64)
            q = np.array(xquat[bf.body_id], dtype=np.float64)
            if bf.last_pos is not None and bf.last_quat is not None:
                moved = float(np.linalg.norm(p - bf.last_pos))
                turned = 2.0 * float(np.arccos(min(1.0, abs(float(np.dot(q, bf.last_quat))))))
                if moved < cfg.min_move_m and turned < cfg.min_turn_rad:
                    continue
            bf.handle.position = p
            bf.handle.wxyz = q
            bf.last_pos, bf.last_quat = p, q
            sent += 1
        return sent
