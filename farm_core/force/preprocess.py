"""FEATS input preprocessing.

A raw GelSight Mini frame is resized to 895x672, 1/7 of each side is cropped (96 rows, 127 columns), the
last column is dropped (640x480) and the result resized to 320x240; the network input is that RGB crop
divided by 255 (no mean/std, no background subtraction). Frames that are already the 320x240 crop (the
device layer's :class:`~farm_core.devices.samples.TactileFrame` images, simulated frames) skip the
geometric part.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np
import numpy.typing as npt
import torch

from farm_core.errors import DataError
from farm_core.force.network import OUTPUT_SIZE, head_map_size, sampled_head_indices
from farm_core.force.windowed import Region

RAW_RESIZE_WH = (895, 672)
CROP_FRACTION = 1.0 / 7.0
CROP_WH = (320, 240)
ImageU8 = npt.NDArray[np.uint8]


def feats_crop(raw: ImageU8, bgr: bool = False) -> ImageU8:
    """Raw sensor frame (HxWx3 uint8, any size) -> the FEATS 240x320x3 uint8 RGB crop.

    ``bgr``: the raw frame is in OpenCV's BGR order (as ``cv2.VideoCapture`` delivers it).
    """
    if raw.ndim != 3 or raw.shape[2] != 3 or raw.dtype != np.uint8:
        raise DataError(f"raw GelSight frame must be HxWx3 uint8, got shape {raw.shape} dtype {raw.dtype}")
    img = cv2.resize(raw, RAW_RESIZE_WH)
    border_rows = int(img.shape[0] * CROP_FRACTION)  # 96
    border_cols = int(np.floor(img.shape[1] * CROP_FRACTION))  # 127
    img = img[border_rows : img.shape[0] - border_rows, border_cols : img.shape[1] - border_cols]
    img = img[:, :-1]  # 640x480
    img = cv2.resize(img, CROP_WH)
    if bgr:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    return np.ascontiguousarray(img)


def check_crop(frame: npt.NDArray[np.generic], what: str = "tactile frame") -> ImageU8:
    """Return ``frame`` if it is a 240x320x3 uint8 RGB crop, else raise :class:`DataError` saying so."""
    if frame.shape != (CROP_WH[1], CROP_WH[0], 3) or frame.dtype != np.uint8:
        raise DataError(
            f"{what} has shape {frame.shape} dtype {frame.dtype}; expected 240x320x3 uint8 RGB (the FEATS crop). "
            "For a raw GelSight Mini frame use raw=True (or feats_crop) to apply the FEATS preprocessing"
        )
    return frame  # type: ignore[return-value]


def to_input_tensor(frames: Sequence[ImageU8] | ImageU8, channels_last: bool = False) -> torch.Tensor:
    """240x320x3 uint8 RGB crop(s) -> N x 3 x 240 x 320 float32 in [0, 1] (FEATS network input)."""
    arr = np.asarray(frames)
    if arr.ndim == 3:
        arr = arr[None]
    if arr.ndim != 4:
        raise DataError(f"expected a 240x320x3 uint8 RGB frame or a batch Nx240x320x3, got shape {arr.shape}")
    for i in range(arr.shape[0]):
        check_crop(arr[i], f"frame {i}")
    t = torch.from_numpy(np.ascontiguousarray(arr)).permute(0, 3, 1, 2).float().div_(255.0)
    if channels_last:
        return t.contiguous(memory_format=torch.channels_last)
    return t.contiguous()


class BackgroundSwap:
    """Replace a frame's low-frequency colour field (illumination, gel tint: what differs most between
    GelSight sensors) with a reference sensor's, keeping the high-frequency content (markers, contact
    edges, texture): ``out = frame - lowpass(frame) + lowpass(reference)``.

    An optional input stage of a checkpoint trained on one sensor's look (the sim-trained estimator);
    FEATS checkpoints do not use it (FEATS: no background subtraction). The low-pass is a Gaussian of
    ``sigma_px`` computed at 1/4 resolution.
    """

    def __init__(self, reference_rgb: ImageU8, sigma_px: float = 24.0) -> None:
        check_crop(np.asarray(reference_rgb), "background reference")
        self.sigma_px = float(sigma_px)
        self.reference_lowpass = self.lowpass(reference_rgb)

    def lowpass(self, frame: ImageU8) -> npt.NDArray[np.float32]:
        """240x320x3 float32 low-frequency part of ``frame``."""
        small = cv2.resize(np.asarray(frame, dtype=np.float32), (80, 60), interpolation=cv2.INTER_AREA)
        small = cv2.GaussianBlur(small, (0, 0), self.sigma_px / 4.0, borderType=cv2.BORDER_REFLECT)
        return np.asarray(cv2.resize(small, CROP_WH, interpolation=cv2.INTER_LINEAR), dtype=np.float32)

    def __call__(self, frame: ImageU8) -> ImageU8:
        """The frame with the reference's low-frequency field (240x320x3 uint8 RGB)."""
        f = np.asarray(check_crop(np.asarray(frame)), dtype=np.float32)
        out = f - self.lowpass(frame) + self.reference_lowpass
        return np.clip(out + 0.5, 0, 255).astype(np.uint8)


#: cv2.transform matrix of the mean of the three colour channels (grey level)
CHANNEL_MEAN = np.full((1, 3), 1.0 / 3.0, np.float32)


#: Gaussian sigma (px) of the local brightness that marker dots are darker than (a few dot pitches wide)
DOT_BRIGHTNESS_SIGMA_PX = 24.0


@dataclass(frozen=True)
class GreyLevels:
    """A 240x320 crop's grey level (channel mean, float32) and its local brightness (a Gaussian of
    :data:`DOT_BRIGHTNESS_SIGMA_PX`): what both the input stage's dot filling and the marker detection
    compare pixels against, computed once per frame when both run (:func:`grey_levels`). Read-only."""

    gray: npt.NDArray[np.float32]
    brightness: npt.NDArray[np.float32]


def grey_levels(crop: ImageU8 | npt.NDArray[np.float32]) -> GreyLevels:
    """:class:`GreyLevels` of a 240x320x3 RGB crop (uint8, or float32 grey levels)."""
    f = np.asarray(crop, dtype=np.float32)
    gray = np.asarray(cv2.transform(f, CHANNEL_MEAN), dtype=np.float32)
    brightness = half_resolution_blur(gray, DOT_BRIGHTNESS_SIGMA_PX)
    gray.setflags(write=False)
    brightness.setflags(write=False)
    return GreyLevels(gray, brightness)


def half_resolution_blur(img: npt.NDArray[np.float32], sigma_px: float) -> npt.NDArray[np.float32]:
    """A Gaussian of ``sigma_px`` (full-resolution px) of a 240x320 float32 image (any channels), computed
    at 160x120 and resized back: the wide low-passes of the input stages and the marker detection."""
    small = cv2.resize(img, (160, 120), interpolation=cv2.INTER_AREA)
    small = cv2.GaussianBlur(small, (0, 0), sigma_px / 2.0, borderType=cv2.BORDER_REFLECT)
    return np.asarray(cv2.resize(small, CROP_WH, interpolation=cv2.INTER_LINEAR), dtype=np.float32)


class ContactHighPass:
    """Sensor-independent input stage: the marker-free high-frequency part of the gel image.

    Marker dots (pixels darker than ``dot_ratio`` x the local brightness, grown by ``dot_grow_px``) are
    filled from their surroundings (normalised convolution), the low-frequency field (Gaussian of
    ``sigma_px``: illumination, gel tint, background shading) is subtracted, and the rest is amplified by
    ``gain`` around mid-grey: ``out = 128 + gain * (gel - lowpass(gel))``. What remains is what contact
    adds (shading at the indentation's slopes, object texture), so an estimator trained on one sensor's
    look reads another's. Marker motion is removed with the markers, so shear is not observable through
    this stage.

    ``position_code`` (grey levels) adds two fixed ramps, red from left to right and green from top to
    bottom, each spanning +-``position_code``: the image's position on the pad, which the high-pass takes
    away with the illumination. Why it may matter: FEATS's unpadded U-Net is translation equivariant, and
    its 24x32 output cells are computed at the centre 52x132 of its 240x320 input while each labels a
    tenth of the whole pad, so a cell needs a cue to where it is (the raw GelSight frame carries one in its
    illumination field). In pilots the ramps gave no clear gain; :class:`CellAlignedHighPass` removes the
    need for a cue instead. 0 turns the code off (the first sim-trained weights).
    """

    def __init__(
        self,
        sigma_px: float = 12.0,
        gain: float = 3.0,
        dot_ratio: float = 0.85,
        dot_grow_px: int = 4,
        position_code: float = 0.0,
    ):
        self.sigma_px = float(sigma_px)
        self.gain = float(gain)
        self.dot_ratio = float(dot_ratio)
        self.dot_grow_px = int(dot_grow_px)
        self.position_code = float(position_code)
        self._kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * dot_grow_px + 1, 2 * dot_grow_px + 1))
        h, w = CROP_WH[1], CROP_WH[0]
        code = np.zeros((h, w, 3), np.float32)
        code[..., 0] = np.linspace(-1.0, 1.0, w, dtype=np.float32)[None, :]
        code[..., 1] = np.linspace(-1.0, 1.0, h, dtype=np.float32)[:, None]
        self._offset = 128.5 + self.position_code * code  # +0.5 so the truncating cast rounds

    def to_dict(self) -> dict[str, float]:
        return {
            "sigma_px": self.sigma_px,
            "gain": self.gain,
            "dot_ratio": self.dot_ratio,
            "dot_grow_px": self.dot_grow_px,
            "position_code": self.position_code,
        }

    def __call__(self, frame: ImageU8, levels: GreyLevels | None = None) -> ImageU8:
        """240x320x3 uint8 RGB -> 240x320x3 uint8 high-pass image (mid-grey where nothing touches);
        ``levels``: the frame's :func:`grey_levels` when the caller has them."""
        gel = self.signal(frame, levels)
        gel *= self.gain
        gel += self._offset  # mid-grey (and the position code)
        np.clip(gel, 0, 255, out=gel)
        return gel.astype(np.uint8)

    def signal(self, frame: ImageU8, levels: GreyLevels | None = None) -> npt.NDArray[np.float32]:
        """240x320x3 uint8 RGB -> 240x320x3 float32 marker-free high-pass (grey levels, signed, before the
        gain; zero where nothing touches). ``levels``: the frame's :func:`grey_levels`, if at hand."""
        # OpenCV kernels throughout: the same numbers as the numpy formulation in the class docstring (IEEE
        # products and quotients), without numpy's slow broadcasting over 3 channels (this runs on every
        # frame in front of the estimator)
        f = np.asarray(check_crop(np.asarray(frame)), dtype=np.float32)
        lv = levels if levels is not None else grey_levels(f)
        threshold = lv.brightness * np.float32(self.dot_ratio)
        dots = cv2.dilate(cv2.compare(lv.gray, threshold, cv2.CMP_LT), self._kernel)  # 255 on marker dots
        keep_u8 = cv2.bitwise_not(dots)
        keep = keep_u8.astype(np.float32)
        keep *= 1.0 / 255.0
        weight = half_resolution_blur(keep, 6.0)
        np.maximum(weight, 1e-3, out=weight)
        masked = np.asarray(cv2.multiply(f, cv2.merge((keep, keep, keep))), dtype=np.float32)
        gel = half_resolution_blur(masked, 6.0)
        # dots filled from their surroundings (normalised convolution)
        gel = np.asarray(cv2.divide(gel, cv2.merge((weight, weight, weight))), dtype=np.float32)
        cv2.copyTo(f, keep_u8, gel)  # off the dots, the frame itself
        gel = np.asarray(cv2.subtract(gel, half_resolution_blur(gel, self.sigma_px)), dtype=np.float32)
        return gel


#: Gaussian sigma of the anti-aliasing before the cell-aligned resampling, per source pixel the
#: resampling steps over (about the sigma that keeps aliasing of a box down-sampling below the noise)
ANTIALIAS_SIGMA_PER_STEP = 0.4
#: the grey level of the cell-aligned input everywhere outside the pad's resampled image
CELL_ALIGNED_BACKGROUND_U8 = 128


def _cell_aligned_axis(n_head: int, n_out: int, n_in: int) -> npt.NDArray[np.float32]:
    """Source coordinate (input pixels) for each of ``n_head`` head-map positions along one axis: the head
    index the nearest resize reads for output cell ``i`` gets the centre of that cell's input pixels,
    linear between them and at the mean step beyond the ends."""
    cell = n_in / n_out
    picked = np.asarray(sampled_head_indices(n_head, n_out), dtype=np.float64)
    centres = cell * np.arange(n_out) + (cell - 1) / 2.0
    a = np.arange(n_head, dtype=np.float64)
    step = n_in / n_head
    src = np.interp(a, picked, centres)
    src = np.where(a < picked[0], centres[0] + (a - picked[0]) * step, src)
    src = np.where(a > picked[-1], centres[-1] + (a - picked[-1]) * step, src)
    return src.astype(np.float32)


class CellAlignedHighPass:
    """Input stage of the sim-trained estimator: the contact high-pass of :class:`ContactHighPass`,
    resampled so that each force cell's pixels lie where the FEATS network computes that cell's output.

    Why: FEATS's unpadded U-Net computes its head on the centre 52x132 of the 240x320 input
    (:func:`~farm_core.force.network.head_map_size`) and the nearest resize to 24x32 reads cell (i, j)
    from head pixel (floor(i*52/24), floor(j*132/32)), while the cells cover the whole pad (10x10 input
    pixels each). A translation-equivariant network can only map evidence to cells at another place with
    a cue to where it is. Here the pad's high-pass is resampled onto those head pixels (cell centres on
    the pixels read, linear between them; anti-aliased with :data:`ANTIALIAS_SIGMA_PER_STEP`), so a
    cell's evidence sits at its own output and the network learns a local, position-independent map. The
    rest of the input is mid-grey. ``gain`` scales the signed high-pass around mid-grey (128).

    The output is still a 240x320x3 uint8 image, so checkpoints keep the FEATS layout and every backend;
    FEATS reference checkpoints take raw crops and do not use this stage.
    """

    def __init__(
        self,
        gain: float = 2.0,
        sigma_px: float = 12.0,
        dot_ratio: float = 0.85,
        dot_grow_px: int = 4,
    ) -> None:
        self.gain = float(gain)
        self.highpass = ContactHighPass(sigma_px=sigma_px, dot_ratio=dot_ratio, dot_grow_px=dot_grow_px)
        h, w = CROP_WH[1], CROP_WH[0]
        head_h, head_w = head_map_size((h, w))
        self.top, self.left = (h - head_h) // 2, (w - head_w) // 2
        rows = _cell_aligned_axis(head_h, OUTPUT_SIZE[0], h)
        cols = _cell_aligned_axis(head_w, OUTPUT_SIZE[1], w)
        self._map_y = np.repeat(rows[:, None], head_w, axis=1)  # remap wants full (contiguous) maps
        self._map_x = np.repeat(cols[None, :], head_h, axis=0)
        self._sigma_y = ANTIALIAS_SIGMA_PER_STEP * h / head_h
        self._sigma_x = ANTIALIAS_SIGMA_PER_STEP * w / head_w
        self._canvas = np.full((h, w, 3), CELL_ALIGNED_BACKGROUND_U8, np.uint8)

    @property
    def content_region(self) -> Region:
        """The input pixels this stage writes the pad's image into (the head's 52x132 centre); every other
        pixel of its output is :data:`CELL_ALIGNED_BACKGROUND_U8` in all three channels."""
        hh, hw = self._map_y.shape
        return Region(self.top, self.top + hh, self.left, self.left + hw)

    def to_dict(self) -> dict[str, float]:
        hp = self.highpass
        return {"gain": self.gain, "sigma_px": hp.sigma_px, "dot_ratio": hp.dot_ratio, "dot_grow_px": hp.dot_grow_px}

    def __call__(self, frame: ImageU8, levels: GreyLevels | None = None) -> ImageU8:
        """240x320x3 uint8 RGB -> 240x320x3 uint8: mid-grey, with the pad's gained high-pass resampled onto
        the head's 52x132 centre; ``levels``: the frame's :func:`grey_levels` when the caller has them."""
        signal = self.highpass.signal(frame, levels)
        smooth = cv2.GaussianBlur(signal, (0, 0), sigmaX=self._sigma_x, sigmaY=self._sigma_y)
        small = np.asarray(
            cv2.remap(smooth, self._map_x, self._map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT),
            dtype=np.float32,
        )
        small *= np.float32(self.gain)
        small += np.float32(CELL_ALIGNED_BACKGROUND_U8 + 0.5)  # +0.5 so the truncating cast rounds
        np.clip(small, 0, 255, out=small)
        out = self._canvas.copy()
        hh, hw = small.shape[:2]
        out[self.top : self.top + hh, self.left : self.left + hw] = small  # uint8 assignment truncates
        return out
