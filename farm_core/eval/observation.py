"""Environment observations -> the policy's features, exactly as the dataset builder made them.

A task environment (``sim.tasks.env.TaskEnv``) observes in simulator terms; :class:`PolicyObservationAdapter`
turns each observation into the policy's features as :mod:`farm_core.datasets.build` turned the recording
into the training dataset: the wrist frame at the recording's resolution goes through the recorder's JPEG
round trip, the dataset's centre zoom and an ``INTER_AREA`` resize to 96x96; the force image is
:func:`farm_core.force.force_image.force_image` of the 3x24x32 force grid (ground truth or FEATS, as the
dataset's episodes were synchronised); the raw tactile image gets the tactile JPEG round trip and the same
resize; the state holds the grid's total normal force (N, negative when pressing), the grip width (ArUco
from the wrist frame, or the gripper, as the dataset used), the binary gripper state below the dataset's
``gripper_closed_below_m``, and the ee position + 6D rotation.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass
from typing import Any, Literal

import numpy as np
import numpy.typing as npt

from farm_core.calibration.aruco_width import ArucoWidthConfig, ArucoWidthMeter
from farm_core.datasets.images import check_camera_zoom, resize_area, wrist_image
from farm_core.datasets.schema import (
    ACTION,
    FORCE_IMAGE,
    IMAGE,
    IMAGE_FEATURES,
    IMAGE_SIZE,
    POSE_NAMES,
    STATE,
    STATE_NAMES,
    TACTILE_IMAGE,
    FeatureSpec,
    Variant,
    check_variant,
    variant_schema,
)
from farm_core.errors import CalibrationError, ConfigurationError, DataError

Obs = dict[str, Any]
ImageU8 = npt.NDArray[np.uint8]
ForceSource = Literal["gt", "feats"]
WidthSource = Literal["aruco", "gripper"]

#: the recorder's JPEG qualities (``farm_core.recording.recorder_config.RecorderConfig`` defaults)
CAMERA_JPEG_QUALITY = 90
TACTILE_JPEG_QUALITY = 95
#: the wrist camera's native size, used when no recording tells otherwise (width, height)
DEFAULT_CAMERA_SIZE = (848, 480)


def jpeg_roundtrip(image: ImageU8, quality: int) -> ImageU8:
    """The image as the recorder stores and the dataset builder reads it: JPEG at ``quality``, decoded."""
    from farm_core.recording.channels import decode_jpeg, encode_jpeg

    return decode_jpeg(encode_jpeg(np.ascontiguousarray(image, dtype=np.uint8), quality))


@dataclass(frozen=True)
class ObservationConfig:
    """How environment observations become policy features (mirrors :class:`~farm_core.datasets.build.BuildConfig`).

    ``force_source``: the force grid the dataset used (``"gt"`` simulator ground truth, ``"feats"`` the FEATS
    estimate of the tactile image). ``width_source``: ``"aruco"`` (markers in the wrist frame; when they are
    not visible the last measurement, else the gripper width) or ``"gripper"``. ``jpeg``: apply the
    recorder's JPEG round trip (off only for speed experiments). ``camera_size``: (width, height) of the
    wrist frames the recording had; the environment must render at this size. ``camera_zoom``: the centre
    zoom of the wrist frame the dataset was built with (:func:`farm_core.datasets.images.wrist_image`).
    """

    variant: Variant
    image_size: int = IMAGE_SIZE
    force_source: ForceSource = "gt"
    width_source: WidthSource = "aruco"
    gripper_closed_below_m: float = 0.03
    camera_jpeg_quality: int = CAMERA_JPEG_QUALITY
    tactile_jpeg_quality: int = TACTILE_JPEG_QUALITY
    jpeg: bool = True
    camera_size: tuple[int, int] = DEFAULT_CAMERA_SIZE
    camera_zoom: float = 1.0

    def __post_init__(self) -> None:
        check_variant(self.variant)
        check_camera_zoom(self.camera_zoom)
        if self.force_source not in ("gt", "feats"):
            raise ConfigurationError(f"force_source must be 'gt' or 'feats', got {self.force_source!r}")
        if self.width_source not in ("aruco", "gripper"):
            raise ConfigurationError(f"width_source must be 'aruco' or 'gripper', got {self.width_source!r}")

    @property
    def needs_grid(self) -> bool:
        """Whether the variant's features use the force grid (force image or force state)."""
        return FORCE_IMAGE in IMAGE_FEATURES[self.variant] or "force_z" in STATE_NAMES[self.variant]

    @property
    def needs_tactile_image(self) -> bool:
        """Whether the environment must render the raw tactile image (tactile-aware, or FEATS force)."""
        return TACTILE_IMAGE in IMAGE_FEATURES[self.variant] or (self.needs_grid and self.force_source == "feats")

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["camera_size"] = list(self.camera_size)
        return d


GridFn = Callable[[ImageU8], npt.NDArray[np.floating]]


class MemoGrid:
    """A force-grid estimator (tactile image -> 3x24x32 N) that reuses its last result for the same image
    object, so the policy's features and the rollout's force measurement share one FEATS pass."""

    def __init__(self, fn: GridFn) -> None:
        self.fn = fn
        self._image: Any = None
        self._grid: npt.NDArray[np.floating] | None = None

    def __call__(self, image: ImageU8) -> npt.NDArray[np.floating]:
        if self._grid is None or image is not self._image:
            self._grid = self.fn(image)
            self._image = image
        return self._grid

    def force_fn(self, obs: Obs, info: dict[str, Any]) -> float | None:
        """The total normal force (N, FEATS sign) of the observation's tactile image (None without one)."""
        image = obs.get("tactile_image")
        return None if image is None else float(np.asarray(self(image))[2].sum())


class PolicyObservationAdapter:
    """``obs_fn`` for :func:`~farm_core.eval.rollouts.run_rollouts`: one environment observation -> the
    policy's features, keyed and shaped exactly as the variant's dataset (see the module docstring).

    Environment observation keys read: ``image`` (HxWx3 uint8 wrist frame at ``camera_size``), ``pose``
    (9: position m + 6D rotation), ``width_m`` (finger gap, m), ``tactile_grid`` (3x24x32 N per cell,
    FEATS sign; force variants with ``force_source="gt"``), ``tactile_image`` (HxWx3 uint8 raw tactile
    frame; tactile-aware, or ``force_source="feats"``), ``t_ns`` (a value not after the previous one
    starts a new rollout). ``aruco`` is needed for ``width_source="aruco"``, ``feats_grid`` (tactile image
    -> 3x24x32 grid) for ``force_source="feats"``.
    """

    def __init__(
        self,
        config: ObservationConfig,
        aruco: ArucoWidthConfig | None = None,
        feats_grid: GridFn | None = None,
    ) -> None:
        self.config = config
        self.variant: Variant = config.variant
        self.features = {k: v for k, v in variant_schema(config.variant).features.items() if k != ACTION}
        if config.image_size != IMAGE_SIZE:
            self.features = {
                k: (FeatureSpec(k, "image", (config.image_size, config.image_size, 3)) if v.kind == "image" else v)
                for k, v in self.features.items()
            }
        if config.width_source == "aruco" and aruco is None:
            raise ConfigurationError("width_source 'aruco' needs the camera's ArUco width configuration")
        if config.needs_grid and config.force_source == "feats" and feats_grid is None:
            raise ConfigurationError("force_source 'feats' needs a FEATS estimator (tactile image -> force grid)")
        self._meter = ArucoWidthMeter(aruco) if aruco is not None and config.width_source == "aruco" else None
        self._feats = feats_grid
        self._last_width_m: float | None = None
        self._last_t_ns: int | None = None
        self.aruco_misses = 0

    def reset(self) -> None:
        """Forget the last ArUco width (start of a rollout)."""
        self._last_width_m = None
        self._last_t_ns = None

    @staticmethod
    def _get(obs: Obs, key: str) -> Any:
        value = obs.get(key)
        if value is None:
            raise DataError(
                f"environment observation lacks '{key}' (has {', '.join(k for k, v in obs.items() if v is not None)}): "
                "configure the environment to render it (see ObservationConfig.needs_grid / needs_tactile_image)"
            )
        return value

    def _camera(self, obs: Obs) -> ImageU8:
        img = np.asarray(self._get(obs, "image"), dtype=np.uint8)
        w, h = self.config.camera_size
        if img.shape != (h, w, 3):
            raise DataError(
                f"wrist image is {img.shape[1]}x{img.shape[0]}, the recording's camera was {w}x{h}: render the "
                "environment's wrist camera at the recording size"
            )
        return img

    def _width(self, obs: Obs, camera: ImageU8) -> float:
        fallback = float(self._get(obs, "width_m"))
        if self._meter is None:
            return fallback
        try:
            width = float(self._meter.measure(camera).width_m)
        except CalibrationError:
            self.aruco_misses += 1
            width = self._last_width_m if self._last_width_m is not None else fallback
        self._last_width_m = width
        return width

    def _grid(self, obs: Obs) -> npt.NDArray[np.float64]:
        if self.config.force_source == "feats":
            assert self._feats is not None
            grid = self._feats(np.asarray(self._get(obs, "tactile_image"), dtype=np.uint8))
        else:
            grid = self._get(obs, "tactile_grid")
        g = np.asarray(grid, dtype=np.float64)
        if g.ndim != 3 or g.shape[0] != 3:
            raise DataError(f"force grid must be 3xHxW, got shape {g.shape}")
        return g

    def __call__(self, obs: Obs) -> dict[str, np.ndarray]:
        from farm_core.force.force_image import force_image

        t_ns = obs.get("t_ns")
        if t_ns is not None:
            if self._last_t_ns is not None and int(t_ns) <= self._last_t_ns:
                self.reset()
            self._last_t_ns = int(t_ns)
        c = self.config
        size = c.image_size
        camera = self._camera(obs)
        out: dict[str, np.ndarray] = {}
        names = IMAGE_FEATURES[self.variant]
        if IMAGE in names:
            img = jpeg_roundtrip(camera, c.camera_jpeg_quality) if c.jpeg else camera
            out[IMAGE] = wrist_image(img, size, c.camera_zoom)
        grid = self._grid(obs) if c.needs_grid else None
        if FORCE_IMAGE in names:
            assert grid is not None
            out[FORCE_IMAGE] = resize_area(force_image(grid), size)
        if TACTILE_IMAGE in names:
            tac = np.asarray(self._get(obs, "tactile_image"), dtype=np.uint8)
            tac = jpeg_roundtrip(tac, c.tactile_jpeg_quality) if c.jpeg else tac
            out[TACTILE_IMAGE] = resize_area(tac, size)
        pose = np.asarray(self._get(obs, "pose"), dtype=np.float64).reshape(-1)
        if pose.shape != (len(POSE_NAMES),):
            raise DataError(f"observation 'pose' must have {len(POSE_NAMES)} components, got {pose.shape}")
        width = self._width(obs, camera)
        values: dict[str, float] = {n: float(pose[i]) for i, n in enumerate(POSE_NAMES)}
        values["width"] = width
        values["gripper_closed"] = float(width < c.gripper_closed_below_m)
        if grid is not None:
            values["force_z"] = float(grid[2].sum())
        out[STATE] = np.array([values[n] for n in STATE_NAMES[self.variant]], dtype=np.float32)
        return out
