"""A tactile sensor's own marker-dot reference: its gel without contact, as the marker shear registers it.

Every GelSight Mini has its own slightly irregular dot pattern, and the marker shear
(:mod:`farm_core.force.marker_shear`) reads shear as the dots' motion from that pattern, so a sensor other
than the one the shipped reference was taken from needs its own (against another's pattern, dots that did
not move are off by about 1.5 px, which reads as shear). This module makes one from frames of the sensor
with nothing touching (the median of the frames, which removes the camera noise), checks it, saves it as a
PNG and loads it back for the rig (``marker_reference`` in a GelSight Mini's rig settings; written by
``farm calibrate tactile-reference``).
"""

from __future__ import annotations

import hashlib
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt

from farm_core.errors import CalibrationError, DataError
from farm_core.force.marker_shear import MARKER_SPACING_PX, detect_markers, fit_lattice
from farm_core.force.preprocess import CROP_WH, ContactHighPass, check_crop, feats_crop

ImageU8 = npt.NDArray[np.uint8]

#: seconds of the sensor's frames median-combined into a reference
REFERENCE_SECONDS = 1.0
#: fewest marker dots a reference must show: the pad has 63 in view; a press or a smudge hides some
MIN_REFERENCE_DOTS = 40
#: largest local contact signal (grey levels: the 4 px mean of the marker-free high-pass's magnitude) of a
#: reference: a press of a few tenths of a newton or a finger on the gel goes beyond it
NO_CONTACT_MAX_HIGHPASS = 6.0
#: the lattice pitch a reference's dots may have, relative to the GelSight Mini's nominal spacing
PITCH_TOLERANCE = 0.15
#: the dots' largest median distance (px) from the fitted lattice: the pattern is regular to about a pixel
MAX_LATTICE_RESIDUAL_PX = 2.5
#: the blur (px) of the high-pass magnitude before its maximum is taken
_CONTACT_SMOOTH_PX = 4.0


@dataclass(frozen=True, eq=False)
class MarkerReference:
    """A sensor's no-contact crop (240x320x3 uint8 RGB, read-only) and a digest of its pixels (what caches
    key on)."""

    image: ImageU8
    digest: str

    @classmethod
    def of(cls, image: ImageU8) -> MarkerReference:
        crop = np.array(check_crop(np.asarray(image)), dtype=np.uint8, order="C")  # a copy: nobody else edits it
        crop.flags.writeable = False
        return cls(crop, hashlib.blake2b(crop.tobytes(), digest_size=12).hexdigest())


@dataclass(frozen=True)
class ReferenceCheck:
    """What a reference shows: ``dots`` found, the lattice ``pitch_px`` (mean of its two basis lengths),
    the dots' median ``lattice_residual_px`` from it and the ``contact_signal`` (grey levels)."""

    dots: int
    pitch_px: float
    lattice_residual_px: float
    contact_signal: float

    def to_json(self) -> dict[str, Any]:
        return {
            "dots": self.dots,
            "pitch_px": round(self.pitch_px, 3),
            "lattice_residual_px": round(self.lattice_residual_px, 3),
            "contact_signal": round(self.contact_signal, 3),
        }


def contact_signal(crop: ImageU8) -> float:
    """The largest local magnitude (grey levels) of what contact adds to ``crop``: the marker-free
    high-pass of the estimator's input stage, its channel mean blurred by a few pixels."""
    s = ContactHighPass().signal(crop)
    magnitude = np.abs(s).mean(axis=2)
    return float(cv2.GaussianBlur(magnitude, (0, 0), _CONTACT_SMOOTH_PX).max())


def check_reference(crop: ImageU8, dot_ratio: float = 0.85) -> ReferenceCheck:
    """Measure ``crop`` (240x320x3 uint8 RGB) as a reference and raise :class:`CalibrationError` saying what
    is wrong when it cannot be one: too few dots, a pattern off the sensor's lattice, or contact."""
    crop = check_crop(np.asarray(crop))
    points = detect_markers(crop, dot_ratio)
    if len(points) < MIN_REFERENCE_DOTS:
        raise CalibrationError(
            f"the tactile reference shows {len(points)} marker dots, expected at least {MIN_REFERENCE_DOTS}: "
            "check that the sensor's LEDs are on and the gel is clean and uncovered"
        )
    origin, basis = fit_lattice(points)
    if abs(float(np.linalg.det(basis))) < 1e-6 * MARKER_SPACING_PX**2:
        raise CalibrationError("the tactile reference's dots lie on a line, not on the sensor's marker lattice")
    ij = np.round(np.linalg.solve(basis, (points - origin).T).T)
    residual = float(np.median(np.linalg.norm(points - (origin + ij @ basis.T), axis=1)))
    pitch = float(np.linalg.norm(basis, axis=0).mean())
    if abs(pitch / MARKER_SPACING_PX - 1.0) > PITCH_TOLERANCE or residual > MAX_LATTICE_RESIDUAL_PX:
        raise CalibrationError(
            f"the tactile reference's dots do not form the sensor's marker lattice (pitch {pitch:.1f} px, expected "
            f"{MARKER_SPACING_PX:.0f} px +-{PITCH_TOLERANCE:.0%}; median residual {residual:.2f} px, at most "
            f"{MAX_LATTICE_RESIDUAL_PX} px): is this a GelSight Mini frame?"
        )
    signal = contact_signal(crop)
    if signal > NO_CONTACT_MAX_HIGHPASS:
        raise CalibrationError(
            f"something touches the gel (contact signal {signal:.1f}, at most {NO_CONTACT_MAX_HIGHPASS} without "
            "contact): lift everything off the sensor and capture again"
        )
    return ReferenceCheck(len(points), pitch, residual, signal)


def reference_from_frames(frames: Sequence[ImageU8]) -> tuple[MarkerReference, ReferenceCheck]:
    """The per-pixel median of ``frames`` (240x320x3 uint8 RGB crops of one sensor without contact), checked
    by :func:`check_reference`."""
    if len(frames) == 0:
        raise CalibrationError("no tactile frames to make a reference from: is the sensor streaming?")
    try:
        stack = np.stack([check_crop(np.asarray(f)) for f in frames])
    except DataError as err:
        raise CalibrationError(f"tactile reference: {err}") from err
    median = np.median(stack, axis=0) if len(frames) > 1 else stack[0]
    crop = np.asarray(np.round(median), dtype=np.uint8)
    return MarkerReference.of(crop), check_reference(crop)


def save_marker_reference(reference: MarkerReference, path: str | Path) -> Path:
    """Write the reference as a PNG (written under a temporary name and renamed, so a reader never finds
    half a file); returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.tmp.png")
    if not cv2.imwrite(str(tmp), np.ascontiguousarray(reference.image[..., ::-1])):
        raise CalibrationError(f"could not write the tactile reference to '{tmp}'")
    tmp.replace(path)
    return path


def load_marker_reference(path: str | Path) -> MarkerReference:
    """A reference PNG (a 320x240 crop, or a raw sensor frame, which gets the FEATS crop), checked by
    :func:`check_reference`; raises :class:`DataError` naming the file and what is wrong. A relative
    ``path`` is taken from the working directory, like the rig's other calibration files."""
    p = Path(path).expanduser().resolve()  # the message names the file that was looked for
    bgr = cv2.imread(str(p), cv2.IMREAD_COLOR) if p.is_file() else None
    if bgr is None:
        raise DataError(
            f"tactile marker reference '{p}' is missing or not an image: write one with "
            "'farm calibrate tactile-reference' (nothing touching the sensor)"
        )
    rgb: ImageU8 = np.ascontiguousarray(bgr[..., ::-1], dtype=np.uint8)
    if rgb.shape[:2] != (CROP_WH[1], CROP_WH[0]):
        rgb = feats_crop(rgb)
    try:
        check_reference(rgb)
    except CalibrationError as err:
        raise DataError(f"tactile marker reference '{p}' is unusable: {err}") from err
    return MarkerReference.of(rgb)
