"""Simulated GelSight Mini images.

A :class:`GelSightRenderer` turns a :class:`sim.contact.GelContact` (gel indentation ``depth_m`` on the
240x320 image grid, optional tangential displacement ``shear_m``) into a 240x320x3 uint8 RGB frame that
looks like the FEATS crop of a real GelSight Mini:

* the background is a REAL no-contact frame (``assets/gelsight_mini_nocontact.png``), split once into a
  dot-free gel image (the marker dots in-painted) and a marker layer (soft alpha + dot colour);
* shading follows the surface normals of the indented gel under coloured directional lights (the RGB LEDs
  of the sensor), added to the background as the change from the flat gel (Taxim-style difference
  shading), plus a slight whitening where the gel touches the object;
* the marker layer is warped by the shear displacement, so dots move with the gel.

An :class:`Appearance` holds the background and marker layer; the data generator makes randomised variants
of it (lighting, colour, marker placement) so an estimator trained on these images transfers to other
sensors.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from functools import lru_cache
from pathlib import Path

import cv2
import numpy as np
import numpy.typing as npt

from sim.contact import GelContact, TactileRenderer
from sim.gel_pad import IMAGE_COLS, IMAGE_ROWS, PIXEL_SIZE_M

F32 = npt.NDArray[np.float32]
U8 = npt.NDArray[np.uint8]

ASSETS_DIR = Path(__file__).resolve().parent / "assets"
#: the real no-contact FEATS crop of a GelSight Mini (PNG, BGR on disk as OpenCV writes it)
NOCONTACT_PNG = ASSETS_DIR / "gelsight_mini_nocontact.png"


@dataclass(frozen=True)
class Light:
    """A directional light: ``azimuth_deg`` in the image plane (0 = +x, image columns to the right; 90 =
    +y, image rows downwards), ``elevation_deg`` above the gel plane, ``rgb`` gain in grey levels per unit
    of cosine change."""

    azimuth_deg: float
    elevation_deg: float
    rgb: tuple[float, float, float]

    def direction(self) -> F32:
        az, el = np.deg2rad(self.azimuth_deg), np.deg2rad(self.elevation_deg)
        return np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], dtype=np.float32)


def _default_lights() -> tuple[Light, ...]:
    # GelSight Mini: LEDs around the gel; red from one side, blue from the opposite, green across
    return (
        Light(azimuth_deg=0.0, elevation_deg=30.0, rgb=(110.0, 25.0, 80.0)),
        Light(azimuth_deg=180.0, elevation_deg=30.0, rgb=(30.0, 60.0, 120.0)),
        Light(azimuth_deg=90.0, elevation_deg=35.0, rgb=(30.0, 100.0, 45.0)),
        Light(azimuth_deg=270.0, elevation_deg=35.0, rgb=(50.0, 80.0, 40.0)),
    )


@dataclass(frozen=True)
class RenderConfig:
    """Parameters of the image formation.

    ``gel_smoothing_px``: Gaussian sigma applied to the depth before taking normals (the elastomer skin
    cannot follow sharper features). ``contact_whitening``: fraction towards white of the touching area
    (depth >= ``contact_depth_px``). ``dot_shading``: how much of the shading the dark markers show.
    ``noise_std``: sensor noise (grey levels).
    """

    lights: tuple[Light, ...] = field(default_factory=_default_lights)
    gel_smoothing_px: float = 1.2
    contact_whitening: float = 0.16
    contact_depth_px: float = 1.5
    contact_tint_rgb: tuple[float, float, float] = (205.0, 210.0, 235.0)
    dot_shading: float = 0.35
    noise_std: float = 1.0
    seed: int | None = 0


@dataclass(frozen=True)
class Appearance:
    """What a particular sensor looks like without contact: ``gel_rgb`` HxWx3 float32 0..255 (no markers),
    ``dot_alpha`` HxW float32 0..1 marker coverage, ``dot_rgb`` HxWx3 float32 marker colour."""

    gel_rgb: F32
    dot_alpha: F32
    dot_rgb: F32

    def compose_f32(self) -> F32:
        """The no-contact frame of this appearance before quantisation (HxWx3 float32, 0..255)."""
        a = self.dot_alpha[..., None]
        return np.asarray(self.gel_rgb * (1 - a) + self.dot_rgb * a, dtype=np.float32)

    def compose(self) -> U8:
        """The no-contact frame of this appearance (HxWx3 uint8 RGB)."""
        return np.clip(self.compose_f32(), 0, 255).astype(np.uint8)


def load_nocontact_rgb(path: str | Path = NOCONTACT_PNG) -> U8:
    """Load a no-contact frame PNG (BGR on disk) as 240x320x3 uint8 RGB."""
    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise FileNotFoundError(f"no-contact frame '{path}' not found or unreadable")
    if bgr.shape[:2] != (IMAGE_ROWS, IMAGE_COLS):
        raise ValueError(f"no-contact frame '{path}' is {bgr.shape[1]}x{bgr.shape[0]}, expected 320x240")
    return np.ascontiguousarray(bgr[..., ::-1])


def appearance_from_frame(rgb: U8, dot_ratio: float = 0.85) -> Appearance:
    """Split a real no-contact frame into a marker-free gel image and a marker layer.

    Markers are pixels darker than ``dot_ratio`` times the local (blurred) brightness; they are in-painted
    away for the gel image and kept, with a soft edge, as the marker layer.
    """
    gray = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY).astype(np.float32)
    local = cv2.GaussianBlur(gray, (0, 0), 12)
    dark = (gray < dot_ratio * local).astype(np.uint8)
    mask = np.asarray(cv2.morphologyEx(dark, cv2.MORPH_OPEN, np.ones((2, 2), np.uint8)), dtype=np.uint8)
    ellipse = cv2.getStructuringElement
    grown = cv2.dilate(mask, ellipse(cv2.MORPH_ELLIPSE, (13, 13)))
    gel = cv2.inpaint(np.ascontiguousarray(rgb[..., ::-1]), grown, 7, cv2.INPAINT_TELEA)[..., ::-1]
    gel = cv2.GaussianBlur(gel.astype(np.float32), (0, 0), 1.0)
    # the marker layer carries each dot with its halo (the dot's own relief shading), so both move together
    alpha = cv2.GaussianBlur(cv2.dilate(mask, ellipse(cv2.MORPH_ELLIPSE, (9, 9))).astype(np.float32), (0, 0), 1.5)
    alpha = np.clip(alpha * 1.25, 0.0, 1.0)
    dot_rgb = rgb.astype(np.float32)
    return Appearance(gel_rgb=gel.astype(np.float32), dot_alpha=alpha.astype(np.float32), dot_rgb=dot_rgb)


def _light_matrix(lights: tuple[Light, ...]) -> F32:
    """3x3 map from (nx, ny, nz - 1) of a gel normal to the RGB change it causes: the lights' gains times
    their directions, summed over the lights (shading is linear in the normal)."""
    m = np.zeros((3, 3), np.float64)
    for light in lights:
        m += np.outer(np.asarray(light.rgb, dtype=np.float64), light.direction().astype(np.float64))
    return m.astype(np.float32)


def _shading(depth_px: F32, lights: tuple[Light, ...]) -> tuple[F32, F32]:
    """Colour change (HxWx3, grey levels) from the flat gel, and the normals' z component."""
    gy, gx = np.gradient(depth_px)
    # gel surface z = -depth: normal ~ (d depth/dx, d depth/dy, 1)
    nz = np.asarray(1.0 / np.sqrt(gx * gx + gy * gy + 1.0), np.float32)
    normals = cv2.merge((gx * nz, gy * nz, nz - 1.0))
    # one 3x3 colour transform per pixel instead of a broadcast pass per light and channel
    return np.asarray(cv2.transform(normals, _light_matrix(lights)), np.float32), nz


class GelSightRenderer:
    """Renders 240x320x3 uint8 RGB GelSight Mini frames from gel indentation (see the module docstring)."""

    def __init__(self, appearance: Appearance | None = None, config: RenderConfig | None = None) -> None:
        self.appearance = appearance or default_appearance()
        self.config = config or RenderConfig()
        self._rng = np.random.default_rng(self.config.seed)
        ys, xs = np.mgrid[0:IMAGE_ROWS, 0:IMAGE_COLS].astype(np.float32)
        self._xs, self._ys = xs, ys
        self._tint = np.empty((IMAGE_ROWS, IMAGE_COLS, 3), np.float32)
        self._tint[:] = np.asarray(self.config.contact_tint_rgb, dtype=np.float32)
        self._flat_img: F32 | None = None

    def with_(self, appearance: Appearance | None = None, **config: object) -> GelSightRenderer:
        """A renderer with another appearance and/or changed :class:`RenderConfig` fields."""
        cfg = replace(self.config, **config) if config else self.config  # type: ignore[arg-type]
        return GelSightRenderer(appearance or self.appearance, cfg)

    def __call__(self, contact: GelContact) -> U8:
        """Render ``contact`` (the :class:`sim.contact.TactileRenderer` protocol)."""
        return self.render(contact.depth_m, contact.shear_m)

    def render(self, depth_m: npt.ArrayLike, shear_m: npt.ArrayLike | None = None) -> U8:
        """``depth_m``: 240x320 indentation (m, >= 0); ``shear_m``: optional 240x320x2 gel displacement (m,
        x along columns, y along rows). Returns 240x320x3 uint8 RGB.

        Only the region the contact changes (indentation after smoothing, displaced markers, plus a margin
        for the gradient) is shaded; the rest is the no-contact image, so a light touch costs little."""
        depth = np.asarray(depth_m, dtype=np.float32)
        if depth.shape != (IMAGE_ROWS, IMAGE_COLS):
            raise ValueError(f"depth_m has shape {depth.shape}, expected ({IMAGE_ROWS}, {IMAGE_COLS})")
        cfg = self.config
        shear_px: F32 | None = None
        moved: F32 | None = None  # per pixel, the larger of the two marker displacement components (px)
        if shear_m is not None:
            shear = np.asarray(shear_m, dtype=np.float32)
            if shear.shape != (IMAGE_ROWS, IMAGE_COLS, 2):
                raise ValueError(f"shear_m has shape {shear.shape}, expected ({IMAGE_ROWS}, {IMAGE_COLS}, 2)")
            sx, sy = cv2.split(shear)
            moved = np.asarray(cv2.max(np.abs(sx), np.abs(sy)), np.float32) / np.float32(PIXEL_SIZE_M)
            if cv2.minMaxLoc(moved)[1] > SHEAR_VISIBLE_PX:
                shear_px = shear / np.float32(PIXEL_SIZE_M)
            else:
                moved = None
        img = self._flat.copy()
        box = _changed_box(depth, moved, cfg.gel_smoothing_px)
        if box is not None:
            r0, r1, c0, c1 = box
            img[r0:r1, c0:c1] = self._render_region(depth, shear_px, box)
        if cfg.noise_std > 0:
            cv2.scaleAdd(_noise_window(self._rng), float(cfg.noise_std), img, dst=img)
        img += np.float32(0.5)  # so the truncating cast rounds
        np.clip(img, 0, 255, out=img)
        return img.astype(np.uint8)

    @property
    def _flat(self) -> F32:
        """The no-contact image (HxWx3 float32), composed once per renderer."""
        if self._flat_img is None:
            self._flat_img = self.appearance.compose_f32()
        return self._flat_img

    def _render_region(self, depth: F32, shear_px: F32 | None, box: tuple[int, int, int, int]) -> F32:
        """The image inside ``box`` (rows r0:r1, columns c0:c1) with the contact's shading and markers."""
        cfg, app = self.config, self.appearance
        r0, r1, c0, c1 = box
        # smooth a larger window so the blur inside the box sees the same neighbourhood as on the full image
        pad = _blur_reach_px(cfg.gel_smoothing_px)
        R0, R1, C0, C1 = max(0, r0 - pad), min(IMAGE_ROWS, r1 + pad), max(0, c0 - pad), min(IMAGE_COLS, c1 + pad)
        depth_px = np.clip(depth[R0:R1, C0:C1], 0.0, None) / np.float32(PIXEL_SIZE_M)
        if cfg.gel_smoothing_px > 0:
            depth_px = np.asarray(
                cv2.GaussianBlur(depth_px, (0, 0), cfg.gel_smoothing_px, borderType=cv2.BORDER_REFLECT_101),
                dtype=np.float32,
            )
        depth_px = depth_px[r0 - R0 : r1 - R0, c0 - C0 : c1 - C0]
        shade, _ = _shading(depth_px, cfg.lights)
        gel = app.gel_rgb[r0:r1, c0:c1] + shade
        touch = np.clip(depth_px / np.float32(cfg.contact_depth_px), 0.0, 1.0) * np.float32(cfg.contact_whitening)
        # per-channel weights as 3-channel images: numpy broadcasting over a last axis of 3 is slow
        t = cv2.merge((touch, touch, touch))
        gel = gel * (1 - t) + self._tint[r0:r1, c0:c1] * t
        if shear_px is not None:
            mx = self._xs[r0:r1, c0:c1] - shear_px[r0:r1, c0:c1, 0]
            my = self._ys[r0:r1, c0:c1] - shear_px[r0:r1, c0:c1, 1]
            remap = cv2.remap
            alpha = np.asarray(
                remap(app.dot_alpha, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT), np.float32
            )
            dot_rgb = np.asarray(
                remap(app.dot_rgb, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT), np.float32
            )
        else:
            alpha, dot_rgb = app.dot_alpha[r0:r1, c0:c1], app.dot_rgb[r0:r1, c0:c1]
        dot = dot_rgb + shade * np.float32(cfg.dot_shading)
        a = cv2.merge((alpha, alpha, alpha))
        return np.asarray(gel * (1 - a) + dot * a, dtype=np.float32)


#: marker displacement (pixels) below which the markers are drawn where they are
SHEAR_VISIBLE_PX = 1e-3
#: sensor noise comes from a few pre-drawn standard-normal tiles larger than the frame, read at a random
#: tile and offset per frame: drawing 230k normal samples per frame would cost more than the rendering
NOISE_TILES = 4
NOISE_MARGIN_PX = 64


@lru_cache(maxsize=1)
def _noise_bank() -> F32:
    rng = np.random.default_rng(0x6E015E)
    shape = (NOISE_TILES, IMAGE_ROWS + NOISE_MARGIN_PX, IMAGE_COLS + NOISE_MARGIN_PX, 3)
    return rng.standard_normal(shape, dtype=np.float32)


def _noise_window(rng: np.random.Generator) -> F32:
    """A 240x320x3 float32 window of standard-normal noise (per pixel N(0, 1), a new window per call)."""
    tile, dy, dx = rng.integers(NOISE_TILES), rng.integers(NOISE_MARGIN_PX), rng.integers(NOISE_MARGIN_PX)
    return _noise_bank()[tile, dy : dy + IMAGE_ROWS, dx : dx + IMAGE_COLS]


def _blur_reach_px(sigma_px: float) -> int:
    """Pixels a Gaussian blur of ``sigma_px`` reaches (OpenCV's kernel radius is ~4 sigma), plus one."""
    return int(np.ceil(4 * sigma_px)) + 1 if sigma_px > 0 else 0


def _changed_box(depth: F32, moved_px: F32 | None, smoothing_px: float) -> tuple[int, int, int, int] | None:
    """Rows r0:r1 and columns c0:c1 (half-open) outside which the frame equals the no-contact image: the
    indentation grown by the smoothing's reach and the gradient's stencil, and the displaced markers
    (``moved_px``: per pixel the larger marker displacement component, px)."""
    mask = depth > 0
    if moved_px is not None:
        mask |= moved_px > SHEAR_VISIBLE_PX
    x, y, w, h = cv2.boundingRect(mask.view(np.uint8))  # the box of the nonzero pixels
    if w == 0 or h == 0:
        return None
    grow = _blur_reach_px(smoothing_px) + 1  # plus the gradient's one-pixel stencil
    return (
        max(0, y - grow),
        min(IMAGE_ROWS, y + h + grow),
        max(0, x - grow),
        min(IMAGE_COLS, x + w + grow),
    )


@lru_cache(maxsize=1)
def default_appearance() -> Appearance:
    """The appearance of the real GelSight Mini whose no-contact frame ships in ``assets/``."""
    return appearance_from_frame(load_nocontact_rgb())


def default_renderer() -> TactileRenderer:
    """A renderer on the shipped real no-contact frame with the default lights."""
    return GelSightRenderer()
