"""Shear from the motion of a GelSight Mini's marker dots, for estimators whose input stage hides the dots.

The sim-trained FEATS weights read a contact high-pass with the marker dots filled in (so that one trained
network reads sensors of other looks), which leaves shear unobservable to the network. This module reads
it from the dots themselves, the way marker-based GelSight shear estimation does:

1. the dots of a 240x320 RGB crop are found as pixels darker than ``dot_ratio`` x the local brightness,
   each dot's centre is its darkness-weighted centroid (:func:`detect_markers`);
2. the sensor's reference pattern (the dot centres of its no-contact frame) is registered to them by an
   scale, rotation and shift fitted on the dots away from the contact, which takes up a remounted sensor
   (:func:`register_markers`); what remains of each dot's offset is the gel's tangential displacement;
3. the gel is an elastic layer on a rigid backing (the same model as the simulator's,
   :mod:`sim.gel_model`): traction is ``k_t`` times displacement over the contact, and the displacement
   field is the contact's drag profile times one displacement ``u0``. ``u0`` is the least-squares fit of
   the dots' displacements to the drag profile expected from the estimated normal-force grid, and the
   shear total is ``gain * contact_area * u0`` (``gain`` is ``k_t`` x pixel size^3, calibrated on
   simulated presses by ``farm force calibrate-shear``);
4. the total is spread over the cells in proportion to the normal force, as friction is bounded by the
   local pressure (the simulator's ground truth does the same).

Units: pixels of the 240x320 crop (x along columns, y along rows), N for forces, FEATS signs.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from functools import lru_cache
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt

from farm_core.errors import DataError
from farm_core.force.network import OUTPUT_SIZE
from farm_core.force.preprocess import GreyLevels, grey_levels

F64 = npt.NDArray[np.float64]
ImageU8 = npt.NDArray[np.uint8]

CROP_HW = (240, 320)
#: the GelSight Mini's nominal marker pitch in the 320x240 crop (px); the lattice fit refines it per frame
MARKER_SPACING_PX = 33.0
#: dots smaller or larger than this (px, after a 2x2 opening) are noise or merged blobs, not markers
MIN_DOT_AREA_PX = 12
MAX_DOT_AREA_PX = 900
#: a dot whose registered offset is below this (px) counts as one that did not move
STILL_DOT_PX = 2.0
#: a dot farther than this fraction of the pitch from every reference dot is left out (a spurious blob)
MATCH_FRACTION = 0.45
#: the estimated contact is where the (upsampled) normal force exceeds this fraction of its peak
CONTACT_FRACTION = 0.1
#: Gaussian sigma (px) of the gel's drag profile around the contact (the simulator's gel model uses it)
DRAG_SIGMA_PX = 6.0
#: dots where the expected drag is below this are taken as still: the registration is fitted on them
AWAY_DRAG = 0.02
#: fewer still dots than this: the press covers most of the pad, too few dots are left to register the
#: pattern by, and shear is not estimated (zero)
MIN_STILL_DOTS = 12
#: the still dots' median offset (px) above which the reference is taken not to be this sensor's pattern
#: (its own registers to about 0.1 px; another sensor's irregularities leave about 1.5 px): zero shear
MAX_STILL_OFFSET_PX = 0.6
#: the largest shear-to-normal ratio the totals are allowed (static friction of gel on common objects)
MAX_FRICTION = 1.0
#: the reaches (px) of the final refits of the registration, loosest first
REFIT_REACHES_PX = (3.0, 1.5, 0.75, 0.5, 0.5)
#: of the nine pitch offsets, how many of the closest are refitted to pick the right one
REFIT_CANDIDATES = 3
#: a still dot within this (px) of its registered reference dot sits on it (the score of a pitch offset)
SETTLED_DOT_PX = 0.5
#: a refitted pitch offset that puts this fraction of the still dots within SETTLED_DOT_PX is taken at once
ACCEPT_STILL_FRACTION = 0.8
#: fewer registered dots than this: no shear estimate (zero)
MIN_DOTS = 6
#: below this total normal force (N) nothing presses the gel, so nothing can drag it: shear is zero
MIN_NORMAL_N = 0.05


@lru_cache(maxsize=1)
def _pixel_coords() -> tuple[npt.NDArray[np.float32], npt.NDArray[np.float32]]:
    """Column and row of every pixel of the crop, flattened (float32)."""
    ys, xs = np.mgrid[0 : CROP_HW[0], 0 : CROP_HW[1]].astype(np.float32)
    return xs.ravel(), ys.ravel()


def detect_markers(rgb: ImageU8, dot_ratio: float = 0.85, levels: GreyLevels | None = None) -> F64:
    """Centres (n, 2) in px (x, y) of the marker dots of a 240x320x3 uint8 RGB crop: darkness-weighted
    centroids of the dark blobs of marker size; blobs cut by the image border are left out (their centroid
    is biased). ``levels``: the crop's :func:`~farm_core.force.preprocess.grey_levels`, if at hand."""
    if rgb.shape != (*CROP_HW, 3) or rgb.dtype != np.uint8:
        raise DataError(f"marker detection needs a 240x320x3 uint8 RGB crop, got {rgb.shape} {rgb.dtype}")
    lv = levels if levels is not None else grey_levels(rgb)
    gray = lv.gray
    dark = lv.brightness * np.float32(dot_ratio)
    dark -= gray
    np.maximum(dark, 0.0, out=dark)
    mask = cv2.morphologyEx((dark > 0).view(np.uint8), cv2.MORPH_OPEN, np.ones((2, 2), np.uint8))
    n, labels, stats, _ = cv2.connectedComponentsWithStats(mask)
    if n <= 1:
        return np.zeros((0, 2))
    on = np.flatnonzero(labels)  # the dots' pixels only: a fraction of the frame
    lab = labels.ravel()[on]
    wgt = dark.ravel()[on].astype(np.float64)
    xs, ys = _pixel_coords()
    s = np.bincount(lab, weights=wgt, minlength=n)
    sx = np.bincount(lab, weights=wgt * xs[on], minlength=n)
    sy = np.bincount(lab, weights=wgt * ys[on], minlength=n)
    x0, y0, w, h, area = (stats[:, i] for i in range(5))
    keep = (area >= MIN_DOT_AREA_PX) & (area <= MAX_DOT_AREA_PX) & (s > 0)
    keep &= (x0 > 0) & (y0 > 0) & (x0 + w < CROP_HW[1]) & (y0 + h < CROP_HW[0])
    keep[0] = False  # the background
    return np.column_stack([sx[keep] / s[keep], sy[keep] / s[keep]])


def fit_lattice(points: F64, spacing_px: float = MARKER_SPACING_PX, iterations: int = 4) -> tuple[F64, F64]:
    """An affine lattice ``p = origin + i * a + j * b`` through dot centres (n, 2): returns (origin (2,),
    basis 2x2 with columns a, b). The origin comes from the circular mean of the dots' phases on the
    nominal pitch, then the lattice is refitted on the dots within ``STILL_DOT_PX`` of it."""
    basis = np.eye(2) * spacing_px
    phase = np.exp(2j * np.pi * points / spacing_px).mean(axis=0)
    origin = np.angle(phase) / (2 * np.pi) * spacing_px
    inlier = np.ones(len(points), bool)
    for _ in range(iterations):
        ij = np.round(np.linalg.solve(basis, (points - origin).T).T)
        if inlier.sum() < 3:
            break
        x = np.column_stack([np.ones(len(points)), ij])
        sol, *_ = np.linalg.lstsq(x[inlier], points[inlier], rcond=None)
        origin, basis = sol[0], sol[1:].T
        resid = np.linalg.norm(points - (origin + ij @ basis.T), axis=1)
        inlier = resid < max(STILL_DOT_PX, 3.0 * float(np.median(resid)))
    return origin, basis


@dataclass(frozen=True)
class Registration:
    """The reference pattern mapped onto one frame's dots: per detected dot, the index of its reference dot
    (-1: none within reach) and its offset from the mapped reference dot (px); the map (2x3: scale,
    rotation, shift); and the median offset (px) of the still dots it was fitted on, which is a fraction of
    a pixel when the reference is this sensor's pattern."""

    match: npt.NDArray[np.intp]
    offset_px: F64
    affine: F64
    still_offset_px: float

    @property
    def matched(self) -> npt.NDArray[np.bool_]:
        return np.asarray(self.match >= 0)


def _nearest(points: F64, targets: F64) -> tuple[npt.NDArray[np.intp], F64]:
    diff = points[:, None, :] - targets[None, :, :]
    d2 = np.einsum("nmk,nmk->nm", diff, diff)
    j = np.asarray(d2.argmin(axis=1), dtype=np.intp)
    return j, np.sqrt(d2[np.arange(len(points)), j])


def _map(reference: F64, affine: F64) -> F64:
    return np.asarray(reference @ affine[:, :2].T + affine[:, 2], dtype=np.float64)


def _refine(points: F64, reference: F64, affine: F64, limits_px: Sequence[float]) -> F64:
    """Refit the affine map on the dot pairs within each reach in turn (``points``: the dots trusted to be
    still)."""
    for limit in limits_px:
        j, d = _nearest(points, _map(reference, affine))
        use = d < limit
        if use.sum() < MIN_DOTS:
            break
        affine = _fit_similarity(reference[j[use]], points[use])
    return affine


def _fit_similarity(src: F64, dst: F64) -> F64:
    """Least-squares scale, rotation and shift (as a 2x3 affine) taking ``src`` (n, 2) to ``dst``: how a
    remounted or re-cropped sensor's pattern moves. Four parameters stay well posed on a few dots at one
    side of the pad, where a general affine would extrapolate. Closed form: with both sets centred, the
    scaled rotation [[c, -s], [s, c]] has c = sum(x x' + y y') / sum(x^2 + y^2) and s = sum(x y' - y x') /
    sum(x^2 + y^2)."""
    ms, md = src.mean(axis=0), dst.mean(axis=0)
    a, b = src - ms, dst - md
    den = float((a * a).sum())
    if den <= 0.0:
        return np.array([[1.0, 0.0, md[0] - ms[0]], [0.0, 1.0, md[1] - ms[1]]])
    c = float((a * b).sum()) / den
    s = float((a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]).sum()) / den
    rot = np.array([[c, -s], [s, c]])
    return np.column_stack([rot, md - rot @ ms])


def register_markers(
    points: F64,
    reference: F64,
    spacing_px: float = MARKER_SPACING_PX,
    reference_lattice: tuple[F64, F64] | None = None,
    still: npt.NDArray[np.bool_] | None = None,
    initial: F64 | None = None,
) -> Registration:
    """Map the reference dots (m, 2) onto the detected ones (n, 2).

    ``still``: the detected dots that did not move (away from any contact); the map is fitted on those
    only (when there are at least ``MIN_DOTS``), since a large press drags many dots the same way and a
    fit on all of them would follow. The lattices of both sets give the scale and rotation and the offset
    up to a whole pitch; the closest few of the nine offsets around it are refitted, and the one that puts
    the most still dots within ``SETTLED_DOT_PX`` wins, so the sensor's own irregular dot pattern decides
    the pitch ambiguity. ``reference_lattice``: :func:`fit_lattice` of ``reference``, when the caller
    keeps it. ``initial``: a map to try first (the previous frame's: a sensor does not move on its mount
    between frames); it is taken when its refit settles ``ACCEPT_STILL_FRACTION`` of the still dots."""
    fit_on = points if still is None or int(np.count_nonzero(still)) < MIN_DOTS else points[still]
    if initial is not None:
        affine = _refine(fit_on, reference, initial, REFIT_REACHES_PX)
        _, d = _nearest(fit_on, _map(reference, affine))
        if float((d < SETTLED_DOT_PX).sum()) >= ACCEPT_STILL_FRACTION * len(fit_on):
            return _registration(points, reference, fit_on, affine, spacing_px)
    o_p, b_p = fit_lattice(points, spacing_px)
    o_r, b_r = reference_lattice if reference_lattice is not None else fit_lattice(reference, spacing_px)
    m = b_p @ np.linalg.inv(b_r)
    candidates = []
    for ki in (-1, 0, 1):
        for kj in (-1, 0, 1):
            affine = np.column_stack([m, o_p + b_p @ np.array([ki, kj], dtype=np.float64) - m @ o_r])
            _, d = _nearest(fit_on, _map(reference, affine))
            candidates.append((float(np.minimum(d, MATCH_FRACTION * spacing_px).sum()), affine))
    # the lattices alone put the right offset among the closest few; a refit tells those apart
    best: tuple[float, F64] | None = None
    for _, affine in sorted(candidates, key=lambda c: c[0])[:REFIT_CANDIDATES]:
        affine = _refine(fit_on, reference, affine, (MATCH_FRACTION * spacing_px, *REFIT_REACHES_PX))
        _, d = _nearest(fit_on, _map(reference, affine))
        score = float((d < SETTLED_DOT_PX).sum()) + 1e-3 * float((d < STILL_DOT_PX).sum())
        if best is None or score > best[0]:
            best = (score, affine)
        if score >= ACCEPT_STILL_FRACTION * len(fit_on):
            break  # nearly every still dot sits on its reference dot: no other offset can beat it
    assert best is not None
    return _registration(points, reference, fit_on, best[1], spacing_px)


def _registration(points: F64, reference: F64, still: F64, affine: F64, spacing_px: float) -> Registration:
    """The :class:`Registration` of ``points`` under ``affine``, judged on the ``still`` dots it was fitted on."""
    mapped = _map(reference, affine)
    _, d_still = _nearest(still, mapped)
    j, d = _nearest(points, mapped)
    offset = points - mapped[j]
    match = np.where(d < MATCH_FRACTION * spacing_px, j, -1).astype(np.intp)
    return Registration(match=match, offset_px=offset, affine=affine, still_offset_px=float(np.median(d_still)))


def drag_profile(normal_grid_n: npt.ArrayLike) -> tuple[npt.NDArray[np.float32], float]:
    """The gel's expected relative drag (240x320, 1 under the contact, falling off around it) and the
    contact area (px) from a 24x32 normal-force grid (N per cell, negative pressing)."""
    p = np.clip(-np.asarray(normal_grid_n, dtype=np.float32), 0.0, None)
    up = np.asarray(cv2.resize(p, (CROP_HW[1], CROP_HW[0]), interpolation=cv2.INTER_LINEAR), np.float32)
    peak = float(up.max())
    if peak <= 0.0:
        return np.zeros(CROP_HW, np.float32), 0.0
    contact = (up > CONTACT_FRACTION * peak).astype(np.float32)
    drag = np.asarray(cv2.GaussianBlur(contact, (0, 0), DRAG_SIGMA_PX), np.float32)
    drag *= np.float32(1.0 / max(float(drag.max()), 1e-6))
    np.clip(drag, 0.0, 1.0, out=drag)
    return drag * np.float32(0.5) + contact * np.float32(0.5), float(contact.sum())


class MarkerShear:
    """Shear totals and grids from marker motion (see the module docstring).

    ``reference_px``: the sensor's dot centres without contact (m, 2); ``gain_n_per_px3``: N per (px^2 of
    contact x px of displacement). Every sensor has its own slightly irregular dot pattern, so a real
    sensor needs its own reference (:meth:`from_frame` of a no-contact frame, or
    ``ForceEstimator.set_marker_reference``): against another sensor's pattern, the dots that did not move
    are off by the patterns' difference (about 1.5 px), which reads as shear.
    """

    def __init__(self, reference_px: npt.ArrayLike, gain_n_per_px3: float, dot_ratio: float = 0.85) -> None:
        ref = np.asarray(reference_px, dtype=np.float64)
        if ref.ndim != 2 or ref.shape[1] != 2 or len(ref) < MIN_DOTS:
            raise DataError(f"a marker reference needs at least {MIN_DOTS} dot centres (m x 2), got {ref.shape}")
        self.reference_px = ref
        self.gain_n_per_px3 = float(gain_n_per_px3)
        self.dot_ratio = float(dot_ratio)
        self._lattice = fit_lattice(ref)
        self._last_affine: F64 | None = None

    @classmethod
    def from_frame(cls, nocontact_rgb: ImageU8, gain_n_per_px3: float, dot_ratio: float = 0.85) -> MarkerShear:
        """The reference from a no-contact 240x320 RGB crop of the sensor."""
        return cls(detect_markers(nocontact_rgb, dot_ratio), gain_n_per_px3, dot_ratio)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> MarkerShear:
        try:
            return cls(d["reference_px"], float(d["gain_n_per_px3"]), float(d.get("dot_ratio", 0.85)))
        except KeyError as err:
            raise DataError(f"marker shear config lacks {err} (expected reference_px, gain_n_per_px3)") from err

    def to_dict(self) -> dict[str, Any]:
        return {
            "reference_px": [[round(float(x), 3), round(float(y), 3)] for x, y in self.reference_px],
            "gain_n_per_px3": self.gain_n_per_px3,
            "dot_ratio": self.dot_ratio,
        }

    def displacement_feature(self, rgb: ImageU8, normal_grid_n: npt.ArrayLike, levels: GreyLevels | None = None) -> F64:
        """``contact_area * u0`` (2,) in px^3: what the shear total is ``gain`` times. ``levels``: the crop's
        :func:`~farm_core.force.preprocess.grey_levels` when the caller has them (the estimator's input stage
        computes them too)."""
        if -float(np.asarray(normal_grid_n).sum()) < MIN_NORMAL_N:
            return np.zeros(2)
        points = detect_markers(rgb, self.dot_ratio, levels)
        if len(points) < MIN_DOTS:
            return np.zeros(2)
        drag, area_px = drag_profile(normal_grid_n)
        xi = np.clip(np.round(points[:, 0]).astype(int), 0, CROP_HW[1] - 1)
        yi = np.clip(np.round(points[:, 1]).astype(int), 0, CROP_HW[0] - 1)
        g_all = drag[yi, xi].astype(np.float64)
        still = g_all < AWAY_DRAG
        if int(np.count_nonzero(still)) < MIN_STILL_DOTS:
            return np.zeros(2)  # the press covers the pad: nothing left to register against
        reg = register_markers(
            points, self.reference_px, reference_lattice=self._lattice, still=still, initial=self._last_affine
        )
        # a plain attribute: threads sharing the estimator may overwrite each other's, which only costs a
        # full search, since any start is checked
        self._last_affine = reg.affine
        ok = reg.matched
        if ok.sum() < MIN_DOTS or reg.still_offset_px > MAX_STILL_OFFSET_PX:
            return np.zeros(2)  # not this sensor's pattern: shear is not observable against it
        g, d = g_all[ok], reg.offset_px[ok]
        den = float(g @ g)
        if den < 1e-6:
            return np.zeros(2)
        return np.asarray(area_px * (g @ d) / den, dtype=np.float64)

    def totals(self, rgb: ImageU8, normal_grid_n: npt.ArrayLike, levels: GreyLevels | None = None) -> F64:
        """Shear totals (fx, fy) in N (FEATS signs: x along image columns, y along rows), at most
        ``MAX_FRICTION`` times the normal force (the gel slips beyond)."""
        f = self.gain_n_per_px3 * self.displacement_feature(rgb, normal_grid_n, levels)
        limit = MAX_FRICTION * max(0.0, -float(np.asarray(normal_grid_n).sum()))
        norm = float(np.hypot(f[0], f[1]))
        return f * (limit / norm) if norm > limit else f

    def grids(
        self, rgb: ImageU8, normal_grid_n: npt.ArrayLike, levels: GreyLevels | None = None
    ) -> npt.NDArray[np.float32]:
        """2 x 24 x 32 shear grids (N per cell): the totals spread in proportion to the normal force."""
        normal = np.clip(-np.asarray(normal_grid_n, dtype=np.float64), 0.0, None)
        out = np.zeros((2, *OUTPUT_SIZE), np.float32)
        total = float(normal.sum())
        if total <= 0.0:
            return out
        f = self.totals(rgb, normal_grid_n, levels)
        w = normal / total
        out[0], out[1] = w * f[0], w * f[1]
        return out


def fit_gain(features: Sequence[npt.ArrayLike], shear_totals_n: Sequence[npt.ArrayLike]) -> float:
    """Least-squares ``gain`` with ``totals ~ gain * feature`` over pairs of (2,) features and (2,) totals."""
    f = np.asarray(features, dtype=np.float64).reshape(-1)
    t = np.asarray(shear_totals_n, dtype=np.float64).reshape(-1)
    den = float(f @ f)
    if den <= 0.0:
        raise DataError("no marker motion in the calibration presses: cannot fit the shear gain")
    return float(f @ t) / den
