"""Policy evaluation in simulation and the paper's whole experiment (``farm eval``, ``farm reproduce``).

Two parts, both free of simulator imports (the ``sim`` package supplies environments through the callables
and the backend passed in; :mod:`sim.evaluation` wires them up):

**Evaluating a checkpoint.** A task environment (``sim.tasks.env.TaskEnv`` behind
:class:`VariantActionEnv`) executes one action per dataset step. :class:`PolicyObservationAdapter` turns each
environment observation into the policy's features exactly as :mod:`farm_core.datasets.build` turned the
recording into the training dataset: the wrist frame at the recording's resolution goes through the
recorder's JPEG round trip and an ``INTER_AREA`` resize to 96x96; the force image is
:func:`farm_core.force.force_image.force_image` of the 3x24x32 force grid (ground truth or FEATS, as the
dataset's episodes were synchronised); the raw tactile image gets the tactile JPEG round trip and the same
resize; the state holds the grid's total normal force (N, negative when pressing), the grip width (ArUco
from the wrist frame, or the gripper, as the dataset used), the binary gripper state below the dataset's
``gripper_closed_below_m``, and the ee position + 6D rotation. :func:`evaluate_policy` runs the rollouts
(:func:`farm_core.eval.rollouts.run_rollouts`), writes traces and ECDF plots, and reports the success rate
with its Wilson interval and the equal-mass W1 distance to the demonstrations' forces.

**The experiment.** :func:`run_experiment` records expert demonstrations per task, builds the four
variant datasets, trains twelve policies, evaluates each, and writes ``results.json``, ``report.md`` and
plots. Every stage writes a marker ``stages/<name>.json`` when it finishes and ``manifest.json`` tracks
them all; re-running with the same profile skips finished stages, redoes an unfinished one from scratch
(training resumes from its newest checkpoint), so an interrupted run continues where it stopped.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import logging
import math
import shutil
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any, Literal, Protocol

import cv2
import numpy as np
import numpy.typing as npt

from farm_core.atomic_files import write_json_atomic
from farm_core.calibration.aruco_width import ArucoWidthConfig, ArucoWidthMeter
from farm_core.datasets.schema import (
    ACTION,
    ACTION_NAMES,
    FORCE_IMAGE,
    IMAGE,
    IMAGE_FEATURES,
    IMAGE_SIZE,
    POSE_NAMES,
    STATE,
    STATE_NAMES,
    TACTILE_IMAGE,
    VARIANTS,
    FeatureSpec,
    Variant,
    check_variant,
    variant_schema,
)
from farm_core.errors import CalibrationError, ConfigurationError, DataError, FarmError
from farm_core.eval.records import RolloutRecord, load_record
from farm_core.eval.report import write_evaluation
from farm_core.eval.rollouts import ForceFn, RolloutConfig, TaskEnv, default_force, run_rollouts, summarize

log = logging.getLogger(__name__)

Obs = dict[str, Any]
ImageU8 = npt.NDArray[np.uint8]
ForceSource = Literal["gt", "feats"]
WidthSource = Literal["aruco", "gripper"]

#: the tactile sensor's frame rate, the dataset clock (docs/design.md, "Time and rates")
TACTILE_RATE_HZ = 25.0
#: the recorder's JPEG qualities (``farm_core.recording.recorder.RecorderConfig`` defaults)
CAMERA_JPEG_QUALITY = 90
TACTILE_JPEG_QUALITY = 95
#: the wrist camera's native size, used when no recording tells otherwise (width, height)
DEFAULT_CAMERA_SIZE = (848, 480)
TASKS: tuple[str, ...] = ("plant", "grape", "screw")

#: the manifest format of a ``farm reproduce`` folder
EXPERIMENT_FORMAT = "farm-experiment/1"
#: what an experiment folder holds that ``--restart`` discards
EXPERIMENT_PRODUCTS = ("stages", "demos", "datasets", "train", "eval", "plots")


#: success rates (%) and the screw W1 (N) the paper reports, per task and variant
PAPER_SUCCESS_PCT: dict[str, dict[str, float]] = {
    "plant": {"farm": 95, "force-aware": 95, "tactile-aware": 65, "vision-only": 85},
    "grape": {"farm": 95, "force-aware": 85, "tactile-aware": 60, "vision-only": 0},
    "screw": {"farm": 100, "force-aware": 10, "tactile-aware": 40, "vision-only": 0},
}
PAPER_W1_SCREW_N: dict[str, float] = {
    "farm": 0.7538,
    "force-aware": 1.6580,
    "tactile-aware": 4.3801,
    "vision-only": 5.0515,
}


# =====================================================================================================
# observations and actions
# =====================================================================================================
def jpeg_roundtrip(image: ImageU8, quality: int) -> ImageU8:
    """The image as the recorder stores and the dataset builder reads it: JPEG at ``quality``, decoded."""
    from farm_core.recording.channels import decode_jpeg, encode_jpeg

    return decode_jpeg(encode_jpeg(np.ascontiguousarray(image, dtype=np.uint8), quality))


def resize_area(image: ImageU8, size: int) -> ImageU8:
    """HxWx3 -> size x size x 3 with ``INTER_AREA`` (unchanged when already that size), as the builder does."""
    if image.shape[0] == size and image.shape[1] == size:
        return image
    return np.asarray(cv2.resize(image, (size, size), interpolation=cv2.INTER_AREA), dtype=np.uint8)


@dataclass(frozen=True)
class ObservationConfig:
    """How environment observations become policy features (mirrors :class:`~farm_core.datasets.build.BuildConfig`).

    ``force_source``: the force grid the dataset used (``"gt"`` simulator ground truth, ``"feats"`` the FEATS
    estimate of the tactile image). ``width_source``: ``"aruco"`` (markers in the wrist frame; when they are
    not visible the last measurement, else the gripper width) or ``"gripper"``. ``jpeg``: apply the
    recorder's JPEG round trip (off only for speed experiments). ``camera_size``: (width, height) of the
    wrist frames the recording had; the environment must render at this size.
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

    def __post_init__(self) -> None:
        check_variant(self.variant)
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
            out[IMAGE] = resize_area(img, size)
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


class VariantActionEnv:
    """A task environment taking the variant's actions (:data:`~farm_core.datasets.schema.ACTION_NAMES`).

    The wrapped environment takes the 11-dim FARM action (pose 9, width m, force N). ``force-aware`` and
    ``farm`` actions pass unchanged; ``tactile-aware`` gets target force 0 (its environment's gripper runs
    the width-only scheme); ``vision-only`` maps ``gripper_closed >= binary_threshold`` to the fully
    closed width and otherwise to the fully open width (the binary scheme of
    :class:`~farm_core.control.dual_mode.DualModeController`, with its goals at the width map's limits).
    """

    def __init__(
        self,
        env: Any,
        variant: str,
        closed_width_m: float = 0.0,
        open_width_m: float = 0.1,
        binary_threshold: float = 0.5,
    ) -> None:
        self.env = env
        self.variant: Variant = check_variant(variant)
        self.names = ACTION_NAMES[self.variant]
        self.closed_width_m = closed_width_m
        self.open_width_m = open_width_m
        self.binary_threshold = binary_threshold

    def to_env_action(self, action: npt.ArrayLike) -> npt.NDArray[np.float64]:
        a = np.asarray(action, dtype=np.float64).reshape(-1)
        if a.shape != (len(self.names),):
            raise DataError(f"a '{self.variant}' action has {len(self.names)} components {self.names}, got {a.shape}")
        v = dict(zip(self.names, a.tolist(), strict=True))
        if "gripper_closed" in v:
            closed = v["gripper_closed"] >= self.binary_threshold
            width, force = (self.closed_width_m if closed else self.open_width_m), 0.0
        else:
            width, force = v["width"], v.get("force_z", 0.0)
        return np.array([*(v[n] for n in POSE_NAMES), width, force], dtype=np.float64)

    def reset(self, *, seed: int | None = None) -> tuple[Obs, dict[str, Any]]:
        obs, info = self.env.reset(seed=seed)
        return obs, info

    def step(self, action: np.ndarray) -> tuple[Obs, float, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = self.env.step(self.to_env_action(action))
        return obs, float(reward), bool(terminated), bool(truncated), info

    def close(self) -> None:
        close = getattr(self.env, "close", None)
        if callable(close):
            close()


# =====================================================================================================
# checkpoints, datasets and demonstrations
# =====================================================================================================
@dataclass(frozen=True)
class CheckpointInfo:
    """What evaluation needs from a checkpoint's ``config.json``."""

    path: Path
    variant: Variant
    n_obs_steps: int
    n_action_steps: int
    horizon: int
    dataset: Path | None
    features: dict[str, FeatureSpec]
    step: int


def checkpoint_info(path: str | Path) -> CheckpointInfo:
    """Read a checkpoint folder (or a training output folder: its newest checkpoint)."""
    from farm_core.policy.checkpoint import read_config, resolve_checkpoint

    folder = resolve_checkpoint(path)
    pcfg, _, _, doc = read_config(folder)
    ds = doc.get("dataset")
    feats_doc = doc.get("dataset_features") or {}
    features = {k: FeatureSpec.from_dict(v) for k, v in feats_doc.items()} or dict(
        variant_schema(pcfg.variant).features
    )
    return CheckpointInfo(
        path=folder,
        variant=pcfg.variant,
        n_obs_steps=pcfg.n_obs_steps,
        n_action_steps=pcfg.n_action_steps,
        horizon=pcfg.horizon,
        dataset=Path(ds) if ds else None,
        features=features,
        step=int(doc.get("step", 0)),
    )


def _is_dataset(path: Path) -> bool:
    return (path / "dataset.zarr").is_dir() or (path.name.endswith(".zarr") and path.is_dir())


@dataclass
class DemoContext:
    """What a dataset (or a folder of raw episodes) says about its demonstrations.

    ``forces``: one normal-force trace (N, FEATS sign) per demonstration on the dataset clock; ``reason``
    says why there are none. ``dt_s``: the dataset step. ``force_source``/``width_source``: how the
    episodes were synchronised; ``camera_size``: the recorded wrist frame size.
    """

    source: Path | None
    forces: list[npt.NDArray[np.float64]] = field(default_factory=list)
    reason: str | None = None
    dt_s: float = 1.0 / TACTILE_RATE_HZ
    force_source: ForceSource = "gt"
    width_source: WidthSource = "aruco"
    gripper_closed_below_m: float = 0.03
    camera_size: tuple[int, int] = DEFAULT_CAMERA_SIZE
    task: str | None = None
    #: what estimated the demonstrations' force while they were recorded (the episodes' ``derived.force``)
    force_estimator: dict[str, Any] | None = None


#: the digests that together say which estimator made a force (weights, their config, a normalisation file)
FORCE_ESTIMATOR_DIGESTS = ("weights_blake2b", "config_blake2b", "normalization_blake2b")


def _recorded_force_estimator(derived: object, seen: dict[tuple[Any, ...], dict[str, Any]]) -> None:
    """Collect an episode's ``derived.force`` by its digests (old episodes have none)."""
    force = derived.get("force") if isinstance(derived, dict) else None
    if isinstance(force, dict):
        seen.setdefault(tuple(force.get(k) for k in FORCE_ESTIMATOR_DIGESTS), force)


def _one_force_estimator(seen: dict[tuple[Any, ...], dict[str, Any]], where: Path) -> dict[str, Any] | None:
    """The first recorded estimator; a warning when the episodes name more than one."""
    if len(seen) > 1:
        names = sorted({str(f.get("weights")) for f in seen.values()})
        log.warning(
            "the demonstrations under %s had their force estimated by %d estimators (%s)",
            where,
            len(seen),
            ", ".join(names),
        )
    return next(iter(seen.values()), None)


def force_estimator_mismatch(recorded: Mapping[str, Any] | None, used: Mapping[str, Any]) -> str | None:
    """Why rollout forces estimated with ``used`` (:meth:`ForceEstimator.provenance`) may not compare with
    demonstrations whose force ``recorded`` says came from other weights (None when they match or the
    demonstrations do not say)."""
    if not recorded or not recorded.get("weights_blake2b"):
        return None
    if all(recorded.get(k) == used.get(k) for k in FORCE_ESTIMATOR_DIGESTS):
        return None
    return (
        f"the demonstrations' force was estimated with FEATS weights {recorded.get('weights')} "
        f"({recorded.get('weights_blake2b')}), the rollouts estimate it with {used.get('weights')} "
        f"({used.get('weights_blake2b')}): the policy sees forces from another estimator"
    )


def _sync_config(d: Mapping[str, Any]) -> Any:
    from farm_core.datasets.sync import SyncConfig

    names = set(SyncConfig.__dataclass_fields__)
    kwargs = {k: v for k, v in d.items() if k in names}
    if kwargs.get("T_base_tracker") is not None:
        kwargs["T_base_tracker"] = tuple(kwargs["T_base_tracker"])
    return SyncConfig(**kwargs)


def _camera_size(episode_dir: Path) -> tuple[int, int] | None:
    from farm_core.recording import channels as ch
    from farm_core.recording.reader import read_episode

    try:
        ep = read_episode(episode_dir, topics=[ch.TOPIC_CAMERA])
        if not ep.has(ch.TOPIC_CAMERA) or len(ep.stream(ch.TOPIC_CAMERA)) == 0:
            return None
        img = ep.stream(ch.TOPIC_CAMERA).image(0)
    except (FarmError, OSError) as err:
        log.warning("cannot read the camera size of %s: %s", episode_dir, err)
        return None
    return int(img.shape[1]), int(img.shape[0])


def _synced_forces(episode_dirs: Sequence[Path], sync: Any) -> tuple[list[npt.NDArray[np.float64]], list[str]]:
    from farm_core.datasets.sync import synchronize
    from farm_core.recording.reader import read_episode

    traces: list[npt.NDArray[np.float64]] = []
    problems: list[str] = []
    for folder in episode_dirs:
        try:
            synced = synchronize(read_episode(folder), sync, need_camera=False)
        except (FarmError, OSError) as err:
            problems.append(f"{folder.name}: {err}")
            continue
        if synced.force_z_n is None:
            problems.append(f"{folder.name}: no force stream")
            continue
        traces.append(np.asarray(synced.force_z_n, dtype=np.float64))
    return traces, problems


def demo_context(path: str | Path | None) -> DemoContext:
    """Demonstration forces and preprocessing facts from a dataset folder or a folder of raw episodes.

    A dataset with ``force_z`` in its state gives that column per episode; one without (tactile-aware,
    vision-only) gives the force of its source episodes synchronised with the dataset's own parameters;
    raw episodes are synchronised with the default parameters. Never raises for missing data: ``forces``
    is then empty and ``reason`` says why.
    """
    if path is None:
        return DemoContext(None, reason="the checkpoint names no training dataset and no --demos folder was given")
    p = Path(path)
    if not p.exists():
        return DemoContext(p, reason=f"demonstration folder {p} does not exist (moved or deleted?)")
    if _is_dataset(p):
        from farm_core.datasets.store import open_dataset

        try:
            ds = open_dataset(p)
        except FarmError as err:
            return DemoContext(p, reason=f"cannot open dataset {p}: {err}")
        ctx = DemoContext(p, task=ds.task or None)
        ctx.dt_s = int(ds.sync.get("subsample", 1)) / TACTILE_RATE_HZ
        ctx.gripper_closed_below_m = float(ds.attrs.get("build", {}).get("gripper_closed_below_m", 0.03))
        sources = [s.get("sources", {}) for s in ds.source_episodes if isinstance(s, dict)]
        if sources:
            ctx.force_source = "feats" if sources[0].get("force") == "feats" else "gt"
            ctx.width_source = "gripper" if sources[0].get("width") == "gripper" else "aruco"
        seen: dict[tuple[Any, ...], dict[str, Any]] = {}
        for s in ds.source_episodes:
            if isinstance(s, dict):
                _recorded_force_estimator(s.get("derived"), seen)
        ctx.force_estimator = _one_force_estimator(seen, p)
        episode_dirs = [
            Path(s["path"])
            for s in ds.source_episodes
            if isinstance(s, dict) and s.get("path") and Path(s["path"]).is_dir()
        ]
        if episode_dirs:
            size = _camera_size(episode_dirs[0])
            if size is not None:
                ctx.camera_size = size
        names = ds.features[STATE].names if STATE in ds.features else ()
        if "force_z" in names:
            col = list(names).index("force_z")
            state = ds.load(STATE)
            starts = ds.episode_starts()
            ctx.forces = [
                np.asarray(state[s:e, col], dtype=np.float64) for s, e in zip(starts, ds.episode_ends, strict=True)
            ]
        elif episode_dirs:
            ctx.forces, problems = _synced_forces(episode_dirs, _sync_config(ds.sync))
            if not ctx.forces:
                ctx.reason = f"no force in the source episodes of {p}: {'; '.join(problems)}"
        else:
            ctx.reason = f"dataset {p} ({ds.variant}) has no force in its state and its source episodes are gone"
        if not ctx.forces and ctx.reason is None:
            ctx.reason = f"dataset {p} has no episodes"
        return ctx
    from farm_core.datasets.sync import SyncConfig
    from farm_core.recording.episode import iter_episode_dirs

    folders = [p] if (p / "episode.json").is_file() else list(iter_episode_dirs(p))
    if not folders:
        return DemoContext(p, reason=f"{p} is neither a dataset nor a folder of recorded episodes")
    ctx = DemoContext(p)
    size = _camera_size(folders[0])
    if size is not None:
        ctx.camera_size = size
    from farm_core.recording.episode import read_meta

    seen_estimators: dict[tuple[Any, ...], dict[str, Any]] = {}
    for folder in folders:
        with contextlib.suppress(FarmError, OSError, ValueError):
            _recorded_force_estimator(read_meta(folder).derived, seen_estimators)
    ctx.force_estimator = _one_force_estimator(seen_estimators, p)
    ctx.forces, problems = _synced_forces(folders, SyncConfig())
    if not ctx.forces:
        ctx.reason = f"no force in the episodes under {p}: {'; '.join(problems)}"
    return ctx


# =====================================================================================================
# evaluation
# =====================================================================================================
@dataclass
class EvaluationResult:
    """What ``farm eval`` reports (:meth:`to_dict` is its JSON)."""

    task: str
    variant: str
    n: int
    seed: int
    success_rate: float
    ci95: tuple[float, float]
    w1_n: float | None
    w1_reason: str | None
    outcomes: list[dict[str, Any]]
    failures: dict[str, int]
    out: Path | None
    extra: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        d: dict[str, Any] = {
            "task": self.task,
            "variant": self.variant,
            "n": self.n,
            "seed": self.seed,
            "success_rate": self.success_rate,
            "ci95": list(self.ci95),
            "w1_n": self.w1_n,
            "outcomes": self.outcomes,
            "failures": self.failures,
            "out": str(self.out) if self.out is not None else None,
        }
        if self.w1_n is None:
            d["w1_reason"] = self.w1_reason
        d.update(self.extra)
        return d


def outcome_dict(rec: RolloutRecord) -> dict[str, Any]:
    """One rollout's outcome as ``farm eval`` reports it."""
    return {
        "index": rec.index,
        "seed": rec.seed,
        "success": rec.success,
        "failure": rec.failure,
        "peak_force_n": rec.peak_force_n,
        "duration_s": rec.duration_s,
        "steps": rec.steps,
        "wall_s": round(rec.wall_s, 3),
    }


def evaluate_policy(
    env_factory: Callable[[], TaskEnv],
    policy: Any,
    *,
    task: str,
    variant: str,
    n: int,
    seed: int,
    obs_fn: Callable[[Obs], dict[str, np.ndarray]],
    rollout_config: RolloutConfig,
    demos: DemoContext | None = None,
    force_fn: ForceFn = default_force,
    out_dir: str | Path | None = None,
    plots: bool = True,
    progress: Callable[[RolloutRecord], None] | None = None,
) -> EvaluationResult:
    """``n`` rollouts (seeds ``seed..seed+n-1``), their summary, and with ``out_dir`` the evaluation folder
    (:func:`farm_core.eval.report.write_evaluation`: per-rollout JSON/CSV/PNG traces, ``force_ecdf.png``,
    ``summary.json``) plus ``evaluation.json`` (this result). ``force_fn`` measures the rollout force
    (default: the environment's pad force); it must measure what the demonstrations' forces measured."""
    records = run_rollouts(
        env_factory, policy, n, seed, config=rollout_config, force_fn=force_fn, progress=progress, obs_fn=obs_fn
    )
    return evaluation_result(records, task=task, variant=variant, seed=seed, demos=demos, out_dir=out_dir, plots=plots)


def evaluation_result(
    records: Sequence[RolloutRecord],
    *,
    task: str,
    variant: str,
    seed: int,
    demos: DemoContext | None = None,
    out_dir: str | Path | None = None,
    plots: bool = True,
) -> EvaluationResult:
    """Summarise finished rollouts (success rate, Wilson interval, W1 to ``demos``) and, with ``out_dir``,
    write the evaluation folder (see :func:`evaluate_policy`)."""
    demo_forces = demos.forces if demos is not None and demos.forces else None
    if out_dir is not None:
        summary = write_evaluation(records, out_dir, demo_forces=demo_forces, label=variant, plots=plots)
    else:
        summary = summarize(records, demo_forces)
    reason: str | None = None
    if summary.w1_n is None:
        if demo_forces is None:
            reason = demos.reason if demos is not None and demos.reason else "no demonstration forces"
        else:
            reason = "the rollouts recorded no force samples"
    result = EvaluationResult(
        task=task,
        variant=variant,
        n=summary.n,
        seed=seed,
        success_rate=summary.success_rate,
        ci95=summary.ci95,
        w1_n=summary.w1_n,
        w1_reason=reason,
        outcomes=[outcome_dict(r) for r in records],
        failures=summary.failures,
        out=Path(out_dir) if out_dir is not None else None,
    )
    if out_dir is not None:
        write_json(Path(out_dir) / "evaluation.json", result.to_dict())
    return result


def rollout_config_for(info: CheckpointInfo, dt_s: float, max_duration_s: float | None) -> RolloutConfig:
    """Horizons of the checkpoint, the dataset step, and a step cap from ``max_duration_s`` (None: 10 min)."""
    cap_s = 600.0 if max_duration_s is None else max_duration_s
    if cap_s <= 0:
        raise ConfigurationError(f"max duration must be > 0 s, got {cap_s}")
    return RolloutConfig(
        n_obs_steps=info.n_obs_steps,
        n_action_steps=info.n_action_steps,
        max_steps=max(1, math.ceil(cap_s / dt_s - 1e-9)),
        dt_s=dt_s,
    )


# =====================================================================================================
# the experiment
# =====================================================================================================
@dataclass(frozen=True)
class ExperimentProfile:
    """Sizes of one run of the experiment.

    ``demo_max_s``: expert episodes are cut after this much simulated time and kept (None: full episodes,
    only successful ones kept). ``train_preset``/``train_steps``/``train_batch_size``: the policy preset
    and its overrides. ``rollout_max_s``: rollouts are cut (failure ``timeout``) after this much simulated
    time (None: the task's own limit).
    """

    name: str
    tasks: tuple[str, ...] = TASKS
    variants: tuple[str, ...] = VARIANTS
    demos_per_task: int = 30
    demo_max_s: float | None = None
    train_preset: str = "paper"
    train_steps: int | None = None
    train_batch_size: int | None = None
    rollouts: int = 20
    rollout_max_s: float | None = None
    seed: int = 0
    eval_seed: int = 1000
    #: how rollouts step: "env" (one action per environment step) or "runner" (the deployment's policy
    #: runner with its dual-mode controller at the tactile rate); ``eval_latency_s`` None: the chunk time
    #: the policy measures on this machine
    eval_mode: str = "env"
    eval_latency_s: float | None = 0.0

    def __post_init__(self) -> None:
        bad_t = [t for t in self.tasks if t not in TASKS]
        if bad_t or not self.tasks:
            raise ConfigurationError(f"profile tasks must be among {', '.join(TASKS)}, got {self.tasks}")
        for v in self.variants:
            check_variant(v)
        if self.demos_per_task < 1 or self.rollouts < 1:
            raise ConfigurationError("a profile needs at least one demonstration per task and one rollout")
        if self.eval_mode not in ("env", "runner"):
            raise ConfigurationError(f"eval_mode must be 'env' or 'runner', got {self.eval_mode!r}")

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["tasks"] = list(self.tasks)
        d["variants"] = list(self.variants)
        return d

    def fingerprint(self) -> str:
        return hashlib.sha256(json.dumps(self.to_dict(), sort_keys=True).encode()).hexdigest()[:16]


PROFILES: dict[str, ExperimentProfile] = {
    # the paper: 30 demonstrations per task, the paper's network trained 60k steps, 20 rollouts (a GPU job)
    "paper": ExperimentProfile(name="paper"),
    # the plumbing in minutes on a CPU: 2 short demonstrations, a few training steps, one short rollout
    "smoke": ExperimentProfile(
        name="smoke",
        demos_per_task=2,
        demo_max_s=4.5,  # the screw expert touches the screw after ~3.5 s: W1 on screw has forces to compare
        train_preset="smoke",
        train_steps=8,
        train_batch_size=8,
        rollouts=1,
        rollout_max_s=1.6,
    ),
    # the whole experiment on a 2-core CPU in under 10 hours: more demonstrations than the paper's 30 (the
    # CPU preset's small network needs them, docs/policies.md), its policy preset, 20 rollouts each on the
    # deployment path (the policy runner, FEATS force, ArUco width, the chunk latency of this machine)
    "cpu": ExperimentProfile(
        name="cpu",
        demos_per_task=60,
        train_preset="cpu",
        rollouts=20,
        eval_seed=100_000,
        eval_mode="runner",
        eval_latency_s=None,
    ),
}


def get_profile(name: str, **overrides: Any) -> ExperimentProfile:
    if name not in PROFILES:
        raise ConfigurationError(f"unknown profile '{name}' (expected one of {', '.join(PROFILES)})")
    return replace(PROFILES[name], **overrides) if overrides else PROFILES[name]


class ExperimentBackend(Protocol):
    """The simulation side of the experiment (:class:`sim.evaluation.SimBackend` implements it)."""

    def record(self, task: str, n: int, out_dir: Path, seed: int, max_seconds: float | None) -> dict[str, Any]:
        """Record ``n`` expert episodes of ``task`` into ``out_dir`` (created); returns a summary."""
        ...

    def evaluate(
        self,
        checkpoint: Path,
        task: str,
        n: int,
        seed: int,
        out_dir: Path,
        max_duration_s: float | None,
        mode: str = "env",
        latency_s: float | None = 0.0,
    ) -> dict[str, Any]:
        """Evaluate a checkpoint (``farm eval``'s library path); returns :meth:`EvaluationResult.to_dict`."""
        ...


def write_json(path: Path, doc: Any) -> None:
    """Atomic, synced JSON write (:func:`farm_core.atomic_files.write_json_atomic`): a stage marker or the
    manifest is whole after a power cut, so a resumed run never takes a finished stage for an unfinished one."""
    path.parent.mkdir(parents=True, exist_ok=True)
    write_json_atomic(path, doc, indent=1, allow_nan=True, default=str)


StageHook = Callable[[str, str], None]


class StageStore:
    """Done-markers of an experiment folder: ``stages/<name>.json`` plus ``manifest.json``."""

    def __init__(self, root: Path, profile: ExperimentProfile) -> None:
        self.root = root
        self.profile = profile
        self.dir = root / "stages"
        self.manifest_path = root / "manifest.json"
        self.manifest: dict[str, Any] = {}

    def open(self) -> None:
        """Create or check the manifest: an existing folder must hold a run of the same profile."""
        self.root.mkdir(parents=True, exist_ok=True)
        fp = self.profile.fingerprint()
        if self.manifest_path.is_file():
            try:
                self.manifest = json.loads(self.manifest_path.read_text())
            except json.JSONDecodeError as err:
                raise DataError(f"{self.manifest_path} is damaged ({err}): delete it or use another --out") from err
            if self.manifest.get("fingerprint") != fp:
                raise ConfigurationError(
                    f"{self.root} holds a run of another profile ({self.manifest.get('profile', {}).get('name')}, "
                    f"fingerprint {self.manifest.get('fingerprint')}): use a new --out folder, or --restart to "
                    "discard it"
                )
        else:
            self.manifest = {
                "format": EXPERIMENT_FORMAT,
                "profile": self.profile.to_dict(),
                "fingerprint": fp,
                "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
                "stages": {},
            }
            self._save()

    def _save(self) -> None:
        write_json(self.manifest_path, self.manifest)

    def _path(self, name: str) -> Path:
        return self.dir / f"{name.replace('/', '__')}.json"

    def done(self, name: str) -> dict[str, Any] | None:
        p = self._path(name)
        if not p.is_file():
            return None
        try:
            doc = json.loads(p.read_text())
        except json.JSONDecodeError:
            return None
        if doc.get("fingerprint") != self.profile.fingerprint():
            return None
        result: dict[str, Any] = doc.get("result", {})
        return result

    def started(self, name: str) -> None:
        self.manifest["stages"][name] = {"status": "running", "started": time.time()}
        self._save()

    def finish(self, name: str, result: dict[str, Any], seconds: float) -> None:
        write_json(
            self._path(name),
            {"stage": name, "fingerprint": self.profile.fingerprint(), "seconds": round(seconds, 3), "result": result},
        )
        self.manifest["stages"][name] = {"status": "done", "seconds": round(seconds, 3)}
        self._save()


@dataclass
class ExperimentResult:
    """What ``farm reproduce`` reports."""

    profile: str
    out: Path
    results: list[dict[str, Any]]
    ran: list[str]
    skipped: list[str]
    seconds: float
    report: Path
    results_path: Path
    plots: list[Path]

    def to_dict(self) -> dict[str, Any]:
        return {
            "profile": self.profile,
            "out": str(self.out),
            "results": self.results,
            "stages": {"ran": self.ran, "skipped": self.skipped},
            "seconds": round(self.seconds, 3),
            "report": str(self.report),
            "results_json": str(self.results_path),
            "plots": [str(p) for p in self.plots],
        }


def preload_policy_stack() -> None:
    """Import the training stack (torch, diffusers and, through them, triton) now.

    Loading triton's LLVM into a process whose MuJoCo renderer already loaded Mesa's (EGL, llvmpipe)
    crashes the process; importing it before the first render is safe. Call this before any simulation.
    """
    import farm_core.policy.train  # noqa: F401


def train_policy(
    dataset: Path,
    out_dir: Path,
    variant: str,
    preset: str,
    steps: int | None,
    batch_size: int | None,
    device: str | None,
) -> dict[str, Any]:
    """Train one policy with the library trainer (resumes from ``out_dir``'s newest checkpoint)."""
    from farm_core.datasets.store import open_dataset
    from farm_core.datasets.training import split_windows
    from farm_core.policy.config import policy_config_from_features, train_config_for_preset
    from farm_core.policy.train import Trainer

    pcfg = policy_config_from_features(variant, open_dataset(dataset).features, preset)
    overrides: dict[str, Any] = {"steps": steps, "batch_size": batch_size}
    if steps is not None:
        overrides["save_every"] = max(1, steps)
        overrides["log_every"] = max(1, min(steps, 10))
        overrides["warmup_steps"] = min(train_config_for_preset(preset).warmup_steps, max(0, steps // 2))
    tcfg = train_config_for_preset(preset, **overrides)
    ds, val = split_windows(dataset, pcfg.n_obs_steps, pcfg.horizon, tcfg.val_episodes)
    trainer = Trainer(
        pcfg, tcfg, ds, out_dir, device=device, dataset_path=str(Path(dataset).resolve()), val_dataset=val
    )
    result = trainer.run(progress=False)
    return result.to_dict()


def run_experiment(
    profile: ExperimentProfile,
    out: str | Path,
    backend: ExperimentBackend,
    *,
    device: str | None = None,
    progress: Callable[[str], None] | None = None,
    on_stage: StageHook | None = None,
) -> ExperimentResult:
    """Run (or continue) the experiment of ``profile`` in ``out`` (see the module docstring).

    ``on_stage(name, status)`` is called after each stage with ``"ran"`` or ``"skipped"``; an exception
    from it (or a KeyboardInterrupt anywhere) leaves the finished stages marked, so the next call
    continues from there.
    """
    from farm_core.datasets.build import BuildConfig, build_dataset

    preload_policy_stack()
    t0 = time.perf_counter()
    root = Path(out)
    store = StageStore(root, profile)
    store.open()
    say = progress or (lambda m: log.info("%s", m))
    ran: list[str] = []
    skipped: list[str] = []

    def stage(name: str, fn: Callable[[], dict[str, Any]]) -> dict[str, Any]:
        prior = store.done(name)
        if prior is not None:
            skipped.append(name)
            say(f"[reproduce] {name}: done before, skipped")
            if on_stage is not None:
                on_stage(name, "skipped")
            return prior
        say(f"[reproduce] {name}: running")
        store.started(name)
        s0 = time.perf_counter()
        result = fn()
        store.finish(name, result, time.perf_counter() - s0)
        ran.append(name)
        say(f"[reproduce] {name}: done in {time.perf_counter() - s0:.1f} s")
        if on_stage is not None:
            on_stage(name, "ran")
        return result

    results: list[dict[str, Any]] = []
    for t_i, task in enumerate(profile.tasks):
        demos_dir = root / "demos" / task

        def record(task: str = task, demos_dir: Path = demos_dir, t_i: int = t_i) -> dict[str, Any]:
            if demos_dir.exists():  # an interrupted recording: start the task's demonstrations over
                shutil.rmtree(demos_dir)
            summary = backend.record(
                task, profile.demos_per_task, demos_dir, profile.seed + 10_000 * t_i, profile.demo_max_s
            )
            n = int(summary.get("n_episodes", 0))
            if n < 1:
                raise DataError(f"no usable expert demonstration of '{task}' was recorded: see {demos_dir}")
            return {"dir": str(demos_dir), "n_episodes": n, "n_success": summary.get("n_success")}

        stage(f"record/{task}", record)
        for variant in profile.variants:
            ds_dir = root / "datasets" / task / variant
            train_dir = root / "train" / task / variant
            eval_dir = root / "eval" / task / variant

            def build(variant: str = variant, ds_dir: Path = ds_dir, demos_dir: Path = demos_dir) -> dict[str, Any]:
                r = build_dataset(variant, demos_dir, ds_dir, BuildConfig(overwrite=True))
                return {"dir": str(ds_dir), "n_episodes": r.n_episodes, "n_steps": r.n_steps}

            def train(variant: str = variant, ds_dir: Path = ds_dir, train_dir: Path = train_dir) -> dict[str, Any]:
                r = train_policy(
                    ds_dir,
                    train_dir,
                    variant,
                    profile.train_preset,
                    profile.train_steps,
                    profile.train_batch_size,
                    device,
                )
                return {
                    "dir": str(train_dir),
                    "checkpoint": r["checkpoint"],
                    "step": r["step"],
                    "last_loss": r["last_loss"],
                }

            def evaluate(
                task: str = task, train_dir: Path = train_dir, eval_dir: Path = eval_dir, variant: str = variant
            ) -> dict[str, Any]:
                if eval_dir.exists():
                    shutil.rmtree(eval_dir)
                r = backend.evaluate(
                    train_dir,
                    task,
                    profile.rollouts,
                    profile.eval_seed,
                    eval_dir,
                    profile.rollout_max_s,
                    mode=profile.eval_mode,
                    latency_s=profile.eval_latency_s,
                )
                keep = ("success_rate", "ci95", "w1_n", "w1_reason", "n", "failures", "outcomes")
                return {"task": task, "variant": variant, "dir": str(eval_dir), **{k: r.get(k) for k in keep}}

            stage(f"build/{task}/{variant}", build)
            stage(f"train/{task}/{variant}", train)
            ev = stage(f"eval/{task}/{variant}", evaluate)
            results.append(
                {
                    "task": task,
                    "variant": variant,
                    "success_rate": ev.get("success_rate"),
                    "ci95": ev.get("ci95"),
                    "w1_n": ev.get("w1_n"),
                    "n": ev.get("n"),
                    "paper_success_rate": PAPER_SUCCESS_PCT.get(task, {}).get(variant, math.nan) / 100.0,
                    "paper_w1_n": PAPER_W1_SCREW_N.get(variant) if task == "screw" else None,
                }
            )
    plots = write_experiment_plots(root, profile, results)
    results_path = root / "results.json"
    report = root / "report.md"
    doc = {
        "profile": profile.to_dict(),
        "results": results,
        "paper": {"success_pct": PAPER_SUCCESS_PCT, "w1_screw_n": PAPER_W1_SCREW_N},
        "plots": [str(p.relative_to(root)) for p in plots],
    }
    write_json(results_path, doc)
    report.write_text(markdown_report(profile, results, [p.relative_to(root) for p in plots]))
    return ExperimentResult(
        profile=profile.name,
        out=root,
        results=results,
        ran=ran,
        skipped=skipped,
        seconds=time.perf_counter() - t0,
        report=report,
        results_path=results_path,
        plots=plots,
    )


# -- report ------------------------------------------------------------------------------------------
def _pct(x: Any) -> str:
    return "—" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{100.0 * float(x):.0f}"


def _cell(r: Mapping[str, Any]) -> str:
    ci = r.get("ci95") or [None, None]
    paper = PAPER_SUCCESS_PCT.get(str(r["task"]), {}).get(str(r["variant"]))
    paper_s = "—" if paper is None else f"{paper:.0f}"
    return f"{_pct(r.get('success_rate'))} [{_pct(ci[0])}–{_pct(ci[1])}] ({paper_s})"


def markdown_report(profile: ExperimentProfile, results: Sequence[Mapping[str, Any]], plots: Sequence[Path]) -> str:
    """The paper's table with our numbers: success rate % [95 % Wilson interval] (paper %), and W1 on screw."""
    variants = list(profile.variants)
    by = {(str(r["task"]), str(r["variant"])): r for r in results}
    n = max((int(r.get("n") or 0) for r in results), default=0)
    lines = [
        f"# FARM in simulation — profile `{profile.name}`",
        "",
        f"{profile.demos_per_task} expert demonstrations per task, policy preset `{profile.train_preset}`"
        + (f" ({profile.train_steps} training steps)" if profile.train_steps is not None else "")
        + f", {n} rollout(s) per policy"
        + (f" of at most {profile.rollout_max_s:g} s" if profile.rollout_max_s is not None else "")
        + ".",
        "",
        "## Success rate (%)",
        "",
        "Ours [95 % Wilson interval] (paper).",
        "",
        "| task | " + " | ".join(variants) + " |",
        "| --- | " + " | ".join("---" for _ in variants) + " |",
    ]
    for task in profile.tasks:
        cells = [_cell(by[(task, v)]) if (task, v) in by else "—" for v in variants]
        lines.append(f"| {task} | " + " | ".join(cells) + " |")
    lines += ["", "## Wasserstein-1 on screw tightening (N)", "", "Ours (paper); equal-mass weighting.", ""]
    lines += ["| | " + " | ".join(variants) + " |", "| --- | " + " | ".join("---" for _ in variants) + " |"]
    if "screw" in profile.tasks:
        cells = []
        for v in variants:
            r = by.get(("screw", v))
            ours = "—" if r is None or r.get("w1_n") is None else f"{float(r['w1_n']):.4f}"
            paper = PAPER_W1_SCREW_N.get(v)
            cells.append(f"{ours} ({paper:.4f})" if paper is not None else ours)
        lines.append("| W1 | " + " | ".join(cells) + " |")
    else:
        lines.append("| W1 | " + " | ".join("—" for _ in variants) + " |")
    if profile.name == "smoke":
        lines += [
            "",
            "> The `smoke` profile proves the plumbing only: its policies are trained for a handful of steps on a few "
            "short demonstrations and evaluated on short rollouts, so its numbers say nothing about the method.",
        ]
    if plots:
        lines += ["", "## Plots", ""] + [f"![{p.stem}]({p.as_posix()})" for p in plots]
    return "\n".join(lines) + "\n"


def write_experiment_plots(root: Path, profile: ExperimentProfile, results: Sequence[Mapping[str, Any]]) -> list[Path]:
    """``plots/success_rates.png`` (ours vs paper) and, per task, ``plots/<task>_force_ecdf.png`` (the
    demonstrations' and each variant's rollout force distributions with their W1)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    from farm_core.eval.plots import plot_force_ecdf

    out = root / "plots"
    out.mkdir(parents=True, exist_ok=True)
    paths: list[Path] = []
    by = {(str(r["task"]), str(r["variant"])): r for r in results}
    fig = Figure(figsize=(3.2 * len(profile.tasks), 3.6))
    FigureCanvasAgg(fig)
    x = np.arange(len(profile.variants))
    for i, task in enumerate(profile.tasks):
        ax = fig.add_subplot(1, len(profile.tasks), i + 1)
        ours = [
            100.0 * float(by[(task, v)].get("success_rate") or 0.0) if (task, v) in by else 0.0
            for v in profile.variants
        ]
        paper = [PAPER_SUCCESS_PCT.get(task, {}).get(v, 0.0) for v in profile.variants]
        ax.bar(x - 0.2, ours, 0.4, label="ours")
        ax.bar(x + 0.2, paper, 0.4, label="paper", alpha=0.6)
        ax.set_xticks(x, list(profile.variants), rotation=30, ha="right", fontsize=7)
        ax.set_ylim(0, 105)
        ax.set_title(task)
        if i == 0:
            ax.set_ylabel("success rate (%)")
            ax.legend(fontsize=7)
    p = out / "success_rates.png"
    fig.savefig(p, dpi=110, bbox_inches="tight")
    paths.append(p)
    for task in profile.tasks:
        groups: dict[str, list[Any]] = {}
        w1: dict[str, float] = {}
        ds = root / "datasets" / task
        demo_src = next(
            (ds / v for v in ("farm", "force-aware", *VARIANTS) if (ds / v / "dataset.zarr").is_dir()), None
        )
        ctx = demo_context(demo_src) if demo_src is not None else None
        if ctx is not None and ctx.forces:
            groups["demonstrations"] = list(ctx.forces)
        for v in profile.variants:
            rdir = root / "eval" / task / v / "rollouts"
            traces = [load_record(f).force_n for f in sorted(rdir.glob("rollout_*.json"))] if rdir.is_dir() else []
            traces = [t for t in traces if t]
            if traces:
                groups[v] = traces
                r = by.get((task, v))
                if r is not None and r.get("w1_n") is not None:
                    w1[v] = float(r["w1_n"])
        if any(groups.values()):
            paths.append(
                plot_force_ecdf(
                    groups, out / f"{task}_force_ecdf.png", title=f"{task}: normal force distributions", w1_n=w1
                )
            )
    return paths


def reset_experiment(out: str | Path) -> None:
    """Discard an experiment folder's markers and products (``--restart``); other files are left alone.

    Only in a folder that is an experiment's (its ``manifest.json`` says :data:`EXPERIMENT_FORMAT`, or its
    ``stages/`` markers are there when the manifest is damaged): anywhere else ``datasets/``, ``train/``
    and the like may be someone's work, and :class:`ConfigurationError` leaves them alone."""
    root = Path(out)
    present = [n for n in EXPERIMENT_PRODUCTS if (root / n).exists()]
    if present:
        try:
            fmt = json.loads((root / "manifest.json").read_text()).get("format")
        except (OSError, ValueError, AttributeError):
            fmt = None
        if fmt != EXPERIMENT_FORMAT and not (root / "stages").is_dir():
            raise ConfigurationError(
                f"--restart: {root} is not a `farm reproduce` folder (no {EXPERIMENT_FORMAT} manifest.json), so "
                f"its {', '.join(present)} are left alone; give the --out of an experiment"
            )
    for name in EXPERIMENT_PRODUCTS:
        shutil.rmtree(root / name, ignore_errors=True)
    for name in ("manifest.json", "results.json", "report.md"):
        (root / name).unlink(missing_ok=True)


__all__ = [
    "PAPER_SUCCESS_PCT",
    "PAPER_W1_SCREW_N",
    "PROFILES",
    "CheckpointInfo",
    "DemoContext",
    "EvaluationResult",
    "ExperimentBackend",
    "ExperimentProfile",
    "ExperimentResult",
    "MemoGrid",
    "ObservationConfig",
    "PolicyObservationAdapter",
    "StageStore",
    "VariantActionEnv",
    "checkpoint_info",
    "demo_context",
    "evaluate_policy",
    "evaluation_result",
    "get_profile",
    "jpeg_roundtrip",
    "markdown_report",
    "outcome_dict",
    "preload_policy_stack",
    "reset_experiment",
    "resize_area",
    "rollout_config_for",
    "run_experiment",
    "train_policy",
]
