"""Grip width from the wrist camera: the distance between the two finger ArUco markers (UMI style).

Each marker (DICT_4X4_50, ids 0 and 1 by default) is detected with ``cv2.aruco.ArucoDetector``, its pose
estimated with ``cv2.solvePnP`` (IPPE square) from the camera intrinsics and the marker's side length,
and the width is the Euclidean distance between the two marker centres in the camera frame minus
``width_offset_m`` (the centre distance when the finger surfaces touch, a calibration constant).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import numpy.typing as npt

from farm_core.errors import CalibrationError


class MarkersNotVisibleError(CalibrationError):
    """One or both finger markers were not found in the image."""


@dataclass(frozen=True, slots=True)
class CameraIntrinsics:
    """Pinhole intrinsics in pixels (OpenCV convention: pixel centres at integer coordinates) and the
    OpenCV distortion coefficients (k1, k2, p1, p2, k3)."""

    fx: float
    fy: float
    cx: float
    cy: float
    distortion: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0, 0.0)

    def matrix(self) -> npt.NDArray[np.float64]:
        """The 3x3 camera matrix K."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])


@dataclass(frozen=True, slots=True)
class ArucoWidthConfig:
    """What the width measurement needs: intrinsics, marker side (the black square, m), ids, offset."""

    intrinsics: CameraIntrinsics
    marker_size_m: float
    width_offset_m: float = 0.0
    marker_ids: tuple[int, int] = (0, 1)
    dictionary: str = "DICT_4X4_50"
    min_marker_px: float = 8.0
    refine_corners: bool = True

    def __post_init__(self) -> None:
        if not self.marker_size_m > 0:  # also NaN
            raise CalibrationError("ArUco width: marker_size_m must be > 0 (measure the black square)")
        if not hasattr(cv2.aruco, self.dictionary):
            raise CalibrationError(f"ArUco width: unknown dictionary '{self.dictionary}' (e.g. DICT_4X4_50)")


@dataclass(frozen=True, slots=True)
class WidthMeasurement:
    """Result: ``width_m``, the marker centres (3,) in the camera frame (m) by id, and the raw distance."""

    width_m: float
    centre_distance_m: float
    centres_m: dict[int, npt.NDArray[np.float64]]


class ArucoWidthMeter:
    """Measures grip width from HxWx3 uint8 RGB (or HxW grey) wrist images."""

    def __init__(self, config: ArucoWidthConfig) -> None:
        self.config = config
        dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, config.dictionary))
        params = cv2.aruco.DetectorParameters()
        if config.refine_corners:
            params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
        self._detector = cv2.aruco.ArucoDetector(dictionary, params)
        s = config.marker_size_m / 2.0
        # corner order of cv2.aruco: top-left, top-right, bottom-right, bottom-left
        self._object_pts = np.array([[-s, s, 0.0], [s, s, 0.0], [s, -s, 0.0], [-s, -s, 0.0]], dtype=np.float64)
        self._K = config.intrinsics.matrix()
        self._dist = np.asarray(config.intrinsics.distortion, dtype=np.float64)

    def detect(self, image: npt.NDArray[np.uint8]) -> dict[int, npt.NDArray[np.float32]]:
        """Corners (4x2 pixels) of every detected marker by id."""
        if image.ndim == 3:
            grey = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
        elif image.ndim == 2:
            grey = image
        else:
            raise CalibrationError(f"ArUco width: expected an HxW or HxWx3 image, got shape {image.shape}")
        corners, ids, _ = self._detector.detectMarkers(grey)
        out: dict[int, npt.NDArray[np.float32]] = {}
        if ids is None:
            return out
        for c, i in zip(corners, ids.reshape(-1), strict=True):
            out[int(i)] = np.asarray(c, dtype=np.float32).reshape(4, 2)
        return out

    def marker_centre_m(self, corners: npt.NDArray[np.float32]) -> npt.NDArray[np.float64]:
        """Marker centre (3,) in the camera frame (m) from its 4 image corners."""
        ok, _rvec, tvec = cv2.solvePnP(
            self._object_pts, corners.astype(np.float64), self._K, self._dist, flags=cv2.SOLVEPNP_IPPE_SQUARE
        )
        if not ok:
            raise CalibrationError("ArUco width: solvePnP failed for a marker; check the intrinsics")
        return np.asarray(tvec, dtype=np.float64).reshape(3)

    def measure(self, image: npt.NDArray[np.uint8]) -> WidthMeasurement:
        """Width from one image; raises :class:`MarkersNotVisibleError` naming the missing ids."""
        found = self.detect(image)
        ids = self.config.marker_ids
        missing = [i for i in ids if i not in found]
        if missing:
            raise MarkersNotVisibleError(
                f"ArUco width: marker id(s) {missing} not visible (found {sorted(found)}); check that the "
                "finger markers are in view, lit, and not occluded, and that the dictionary is "
                f"{self.config.dictionary}"
            )
        centres: dict[int, npt.NDArray[np.float64]] = {}
        for i in ids:
            c = found[i]
            side = float(np.mean(np.linalg.norm(c - np.roll(c, 1, axis=0), axis=1)))
            if side < self.config.min_marker_px:
                raise MarkersNotVisibleError(
                    f"ArUco width: marker {i} is only {side:.1f} px wide (< {self.config.min_marker_px}); "
                    "use a higher camera resolution"
                )
            centres[i] = self.marker_centre_m(c)
        dist = float(np.linalg.norm(centres[ids[0]] - centres[ids[1]]))
        return WidthMeasurement(width_m=dist - self.config.width_offset_m, centre_distance_m=dist, centres_m=centres)


def measure_width_m(image: npt.NDArray[np.uint8], config: ArucoWidthConfig) -> float:
    """Grip width (m) from one wrist image; see :class:`ArucoWidthMeter`."""
    return ArucoWidthMeter(config).measure(image).width_m
