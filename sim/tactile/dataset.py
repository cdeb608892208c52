"""Paired simulated GelSight Mini data: (tactile image, ground-truth 3x24x32 force grid).

Each sample presses a procedural rigid indenter (sphere, ellipsoid, lying cylinder, flat round punch,
cuboid face, prism edge; random size, pose, surface texture) into the gel. The force is tied to the
indentation so that the image determines it (a thin elastic layer on a rigid backing, Winkler model):

* normal: ``fz = -k * integral(depth dA)`` with the stiffness ``k`` drawn in a narrow band;
* shear: the gel under the contact is dragged by a displacement ``u0`` (marker dots move with it) and
  ``|f_t| = k_t * A_contact * |u0|``.

The grid is :func:`sim.gel_pad.grid_from_depth` of the depth and these totals (the same conversion the
simulated rig uses), and the image is rendered by :class:`sim.tactile.render.GelSightRenderer` with a
randomised :class:`~sim.tactile.render.Appearance` (colour, illumination, marker placement and size,
light strength) so the estimator does not learn one sensor's background.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, replace

import cv2
import numpy as np
import numpy.typing as npt

from sim.gel_pad import IMAGE_COLS, IMAGE_ROWS, PIXEL_SIZE_M, grid_from_depth
from sim.tactile.render import Appearance, GelSightRenderer, Light, RenderConfig, default_appearance

F32 = npt.NDArray[np.float32]
F64 = npt.NDArray[np.float64]
U8 = npt.NDArray[np.uint8]

SHAPES = ("sphere", "ellipsoid", "cylinder", "punch", "cuboid", "edge")
_FAR_M = 1.0  # height of the indenter "outside" its footprint: never touches


@dataclass(frozen=True)
class DatasetConfig:
    """Parameters of the generator (SI units).

    ``stiffness_n_per_m3`` (normal) and ``shear_stiffness_n_per_m3`` (tangential) per unit area and
    indentation/displacement, each scaled per sample by ``1 + U(-stiffness_spread, stiffness_spread)``.
    Normal forces are drawn uniformly in ``[0, max_normal_force_n]`` (capped by ``max_depth_m``), a
    fraction ``no_contact_fraction`` of samples has no contact at all, and the tangential force is up to
    ``max_friction`` times the normal force (capped by ``max_shear_disp_m``). ``randomize_appearance``
    perturbs the sensor look per sample (``nominal_fraction`` of samples keep the shipped look).
    """

    stiffness_n_per_m3: float = 3.0e8
    stiffness_spread: float = 0.03
    shear_stiffness_n_per_m3: float = 6.0e7
    max_normal_force_n: float = 20.0
    max_depth_m: float = 1.6e-3
    max_shear_disp_m: float = 0.7e-3
    max_friction: float = 0.4
    no_contact_fraction: float = 0.08
    gel_blur_px: float = 2.0
    texture_amp_m: float = 25e-6
    randomize_appearance: bool = True
    nominal_fraction: float = 0.25


@dataclass(frozen=True)
class TactileSample:
    """One pair: ``image`` 240x320x3 uint8 RGB, ``grid_n`` 3x24x32 (shear x, shear y, normal z; N per
    cell; normal negative), ``total_n`` (fx, fy, fz) N, ``depth_m`` 240x320, ``shear_m`` 240x320x2,
    ``shape`` the indenter kind ("none" without contact)."""

    image: U8
    grid_n: F64
    total_n: F64
    depth_m: F32
    shear_m: F32 | None
    shape: str


def pixel_coords_m() -> tuple[F32, F32]:
    """x (columns) and y (rows) of the 240x320 pixel centres in metres, origin at the image centre."""
    ys, xs = np.mgrid[0:IMAGE_ROWS, 0:IMAGE_COLS].astype(np.float32)
    return (xs - (IMAGE_COLS - 1) / 2) * np.float32(PIXEL_SIZE_M), (ys - (IMAGE_ROWS - 1) / 2) * np.float32(
        PIXEL_SIZE_M
    )


def indenter_height(
    shape: str, x_m: F32, y_m: F32, params: dict[str, float], center_m: tuple[float, float], angle_rad: float
) -> F32:
    """Height (m, >= 0 where it can touch, large outside the footprint) of an indenter's surface above its
    lowest point, on the pixel grid ``x_m``/``y_m``; ``params`` are the shape's sizes in metres."""
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    u = (x_m - center_m[0]) * c + (y_m - center_m[1]) * s
    v = -(x_m - center_m[0]) * s + (y_m - center_m[1]) * c
    p = params
    if shape == "sphere":
        r2 = u * u + v * v
        R = p["radius"]
        h = np.where(r2 < R * R, R - np.sqrt(np.clip(R * R - r2, 0, None)), _FAR_M)
    elif shape == "ellipsoid":
        q = (u / p["a"]) ** 2 + (v / p["b"]) ** 2
        h = np.where(q < 1, p["c"] * (1 - np.sqrt(np.clip(1 - q, 0, None))), _FAR_M)
    elif shape == "cylinder":
        R, L = p["radius"], p["half_length"]
        h = np.where((np.abs(v) < R) & (np.abs(u) < L), R - np.sqrt(np.clip(R * R - v * v, 0, None)), _FAR_M)
    elif shape == "punch":
        r = np.sqrt(u * u + v * v)
        h = np.clip(r - p["radius"], 0, None) ** 2 / (2 * p["fillet"])
    elif shape == "cuboid":
        du = np.clip(np.abs(u) - p["half_x"], 0, None)
        dv = np.clip(np.abs(v) - p["half_y"], 0, None)
        h = (du * du + dv * dv) / (2 * p["fillet"]) + p["tilt_x"] * u + p["tilt_y"] * v
    elif shape == "edge":
        t, rho, L = p["slope"], p["tip_radius"], p["half_length"]
        h = t * (np.sqrt(v * v + rho * rho) - rho) + np.clip(np.abs(u) - L, 0, None) ** 2 / (2 * p["fillet"])
    else:
        raise ValueError(f"unknown indenter shape '{shape}' (known: {', '.join(SHAPES)})")
    h = np.asarray(h, dtype=np.float32)
    if p.get("texture_amp", 0.0) > 0:
        phase = (u * np.cos(p["texture_dir"]) + v * np.sin(p["texture_dir"])) / p["texture_period"]
        h = h + np.float32(p["texture_amp"]) * (1 + np.sin(2 * np.pi * phase)).astype(np.float32)
    return (h - h.min()).astype(np.float32)


def sample_shape_params(shape: str, rng: np.random.Generator, texture_amp_m: float) -> dict[str, float]:
    """Random sizes for ``shape`` (m), with an optional surface texture of up to ``texture_amp_m``."""
    mm = 1e-3
    U = rng.uniform
    if shape == "sphere":
        p = {"radius": U(2.5, 12) * mm}
    elif shape == "ellipsoid":
        p = {"a": U(2, 9) * mm, "b": U(2, 9) * mm, "c": U(2, 8) * mm}
    elif shape == "cylinder":
        p = {"radius": U(1.5, 8) * mm, "half_length": U(3, 14) * mm}
    elif shape == "punch":
        p = {"radius": U(1.5, 6) * mm, "fillet": U(0.3, 2) * mm}
    elif shape == "cuboid":
        p = {
            "half_x": U(1.5, 8) * mm,
            "half_y": U(1.5, 8) * mm,
            "fillet": U(0.3, 2) * mm,
            "tilt_x": U(-0.02, 0.02),
            "tilt_y": U(-0.02, 0.02),
        }
    elif shape == "edge":
        p = {
            "slope": np.tan(np.deg2rad(U(12, 45))),
            "tip_radius": U(0.1, 1.5) * mm,
            "half_length": U(3, 14) * mm,
            "fillet": U(0.5, 2) * mm,
        }
    else:
        raise ValueError(f"unknown indenter shape '{shape}'")
    if texture_amp_m > 3e-6 and rng.random() < 0.5:
        p |= {
            "texture_amp": U(3e-6, texture_amp_m),
            "texture_period": U(0.25, 0.8) * mm,
            "texture_dir": U(0, np.pi),
        }
    return {k: float(v) for k, v in p.items()}


def depth_for_force(height_m: F32, force_n: float, stiffness: float, max_depth_m: float, blur_px: float) -> F32:
    """Gel indentation (240x320, m) of a rigid indenter with surface ``height_m`` pressed so that
    ``stiffness * integral(depth dA)`` equals ``force_n`` (or as close as ``max_depth_m`` allows)."""
    area = PIXEL_SIZE_M**2
    coarse = height_m[::2, ::2]

    def force(d: float) -> float:
        return float(stiffness * np.clip(d - coarse, 0, None).sum() * 4 * area)

    lo, hi = 0.0, max_depth_m
    if force(hi) <= force_n:
        d = hi
    else:
        for _ in range(30):
            mid = 0.5 * (lo + hi)
            if force(mid) < force_n:
                lo = mid
            else:
                hi = mid
        d = 0.5 * (lo + hi)
    depth = np.clip(np.float32(d) - height_m, 0, None).astype(np.float32)
    if blur_px > 0:
        depth = cv2.GaussianBlur(depth, (0, 0), blur_px, borderType=cv2.BORDER_CONSTANT)
    return depth.astype(np.float32)


def randomized_appearance(base: Appearance, rng: np.random.Generator) -> Appearance:
    """A plausible other sensor: colour gain/offset, smooth illumination change, shifted/scaled markers of
    another size."""
    h, w = IMAGE_ROWS, IMAGE_COLS
    gain = rng.uniform(0.78, 1.15, 3).astype(np.float32) * np.float32(rng.uniform(0.85, 1.1))
    offset = rng.uniform(-18, 12, 3).astype(np.float32)
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float32)
    xs, ys = xs / w - 0.5, ys / h - 0.5
    field = (
        1
        + rng.uniform(-0.15, 0.15) * xs
        + rng.uniform(-0.15, 0.15) * ys
        + rng.uniform(-0.25, 0.25) * (xs * xs + ys * ys)
    ).astype(np.float32)
    tint = (1 + rng.uniform(-0.08, 0.08, 3) * xs[..., None] + rng.uniform(-0.08, 0.08, 3) * ys[..., None]).astype(
        np.float32
    )
    gel = (base.gel_rgb * gain + offset) * field[..., None] * tint
    scale = rng.uniform(0.95, 1.08)
    M = np.asarray(cv2.getRotationMatrix2D((w / 2, h / 2), rng.uniform(-2, 2), scale), dtype=np.float64)
    M[:, 2] += rng.uniform(-17, 17, 2)
    alpha = cv2.warpAffine(base.dot_alpha, M, (w, h), borderMode=cv2.BORDER_REFLECT)
    dot = cv2.warpAffine(base.dot_rgb, M, (w, h), borderMode=cv2.BORDER_REFLECT)
    grow = int(rng.integers(-1, 3))
    if grow > 0:
        k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * grow + 1, 2 * grow + 1))
        alpha = cv2.dilate(alpha, k)
        dot = cv2.erode(dot, k)  # min filter: the dark core grows
    elif grow < 0:
        alpha = cv2.erode(alpha, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (3, 3)))
    dot = (dot * gain + offset) * field[..., None] * tint
    return Appearance(
        gel_rgb=gel.astype(np.float32), dot_alpha=alpha.astype(np.float32), dot_rgb=dot.astype(np.float32)
    )


#: the common gain of all the sensor's lights in a randomised look, and each light's and channel's own
#: factor on top; an image does not show the common gain (see :mod:`sim.tactile.force_floor`)
LIGHT_GAIN_RANGE = (0.9, 1.1)
LIGHT_CHANNEL_GAIN_RANGE = (0.92, 1.08)


def _randomized_lights(lights: tuple[Light, ...], rng: np.random.Generator) -> tuple[Light, ...]:
    g = rng.uniform(*LIGHT_GAIN_RANGE)
    return tuple(
        replace(
            lt,
            azimuth_deg=lt.azimuth_deg + rng.uniform(-8, 8),
            elevation_deg=lt.elevation_deg + rng.uniform(-3, 3),
            rgb=tuple(float(c * g * rng.uniform(*LIGHT_CHANNEL_GAIN_RANGE)) for c in lt.rgb),  # type: ignore[arg-type]
        )
        for lt in lights
    )


class TactileDataGenerator:
    """Draws :class:`TactileSample` pairs; deterministic for a given ``seed``."""

    def __init__(self, config: DatasetConfig | None = None, seed: int = 0) -> None:
        self.config = config or DatasetConfig()
        self.rng = np.random.default_rng(seed)
        self.x_m, self.y_m = pixel_coords_m()
        self.base = default_appearance()
        self.render_config = RenderConfig(seed=int(self.rng.integers(1 << 31)))
        self.renderer = GelSightRenderer(self.base, self.render_config)

    def __iter__(self) -> Iterator[TactileSample]:
        while True:
            yield self.sample()

    def sample(self) -> TactileSample:
        """One random pair."""
        cfg, rng = self.config, self.rng
        k_scale = 1 + rng.uniform(-cfg.stiffness_spread, cfg.stiffness_spread)
        if rng.random() < cfg.no_contact_fraction:
            depth = np.zeros((IMAGE_ROWS, IMAGE_COLS), np.float32)
            shear = None
            total = np.zeros(3)
            shape = "none"
        else:
            shape = str(rng.choice(SHAPES))
            params = sample_shape_params(shape, rng, cfg.texture_amp_m)
            center = (
                rng.uniform(-0.45, 0.45) * IMAGE_COLS * PIXEL_SIZE_M,
                rng.uniform(-0.45, 0.45) * IMAGE_ROWS * PIXEL_SIZE_M,
            )
            height = indenter_height(shape, self.x_m, self.y_m, params, center, rng.uniform(0, np.pi))
            target = float(rng.uniform(0.0, cfg.max_normal_force_n))
            depth, shear, total = self.press(height, target, k_scale)
        renderer = self.renderer
        if cfg.randomize_appearance and rng.random() >= cfg.nominal_fraction:
            renderer = GelSightRenderer(
                randomized_appearance(self.base, rng),
                replace(
                    self.render_config,
                    lights=_randomized_lights(self.render_config.lights, rng),
                    contact_whitening=float(rng.uniform(0.06, 0.25)),
                    noise_std=float(rng.uniform(0.5, 3.0)),
                    seed=int(rng.integers(1 << 31)),
                ),
            )
        image = renderer.render(depth, shear)
        grid = grid_from_depth(depth, total)
        return TactileSample(image=image, grid_n=grid, total_n=total, depth_m=depth, shear_m=shear, shape=shape)

    def press(self, height_m: F32, normal_force_n: float, k_scale: float = 1.0) -> tuple[F32, F32 | None, F64]:
        """Press an indenter of surface ``height_m`` with up to ``normal_force_n``; returns depth (m), the
        gel shear displacement (m, HxWx2) and the totals (fx, fy, fz) N tied to them."""
        cfg, rng = self.config, self.rng
        k = cfg.stiffness_n_per_m3 * k_scale
        depth = depth_for_force(height_m, normal_force_n, k, cfg.max_depth_m, cfg.gel_blur_px)
        area_px = PIXEL_SIZE_M**2
        fz = -k * float(depth.sum(dtype=np.float64)) * area_px
        contact = (depth > 0.02 * max(float(depth.max()), 1e-9)).astype(np.float32)
        contact_area = float(contact.sum()) * area_px
        shear: F32 | None = None
        fx = fy = 0.0
        if contact_area > 0 and rng.random() < 0.8:
            kt = cfg.shear_stiffness_n_per_m3 * k_scale
            ft = rng.uniform(0, cfg.max_friction) * abs(fz)
            u0 = min(ft / (kt * contact_area), cfg.max_shear_disp_m)
            phi = rng.uniform(0, 2 * np.pi)
            ux, uy = u0 * np.cos(phi), u0 * np.sin(phi)
            fx, fy = kt * contact_area * ux, kt * contact_area * uy
            drag = cv2.GaussianBlur(contact, (0, 0), 6.0)
            drag = np.clip(drag / max(float(drag.max()), 1e-6), 0, 1) * 0.5 + contact * 0.5
            shear = np.stack([drag * ux, drag * uy], axis=-1).astype(np.float32)
        return depth, shear, np.array([fx, fy, fz], dtype=np.float64)


def cuboid_press(
    half_x_m: float = 4.6e-3,
    half_y_m: float = 4.4e-3,
    center_m: tuple[float, float] = (-0.35e-3, -0.15e-3),
    normal_force_n: float = 8.0,
    seed: int = 0,
) -> tuple[F32, F64]:
    """Depth (240x320, m) and totals of a cuboid face with 3D-print stripes pressed to ``normal_force_n``
    (no shear); the defaults resemble the real frame ``cuboid_10-2-284.png``."""
    gen = TactileDataGenerator(DatasetConfig(stiffness_spread=0.0), seed=seed)
    params = {
        "half_x": half_x_m,
        "half_y": half_y_m,
        "fillet": 0.8e-3,
        "tilt_x": 0.0,
        "tilt_y": 0.0,
        "texture_amp": 40e-6,
        "texture_period": 0.6e-3,
        "texture_dir": np.deg2rad(-40.0),
    }
    height = indenter_height("cuboid", gen.x_m, gen.y_m, params, center_m, 0.0)
    depth = depth_for_force(height, normal_force_n, gen.config.stiffness_n_per_m3, gen.config.max_depth_m, 1.0)
    fz = -gen.config.stiffness_n_per_m3 * float(depth.sum(dtype=np.float64)) * PIXEL_SIZE_M**2
    return depth, np.array([0.0, 0.0, fz])
