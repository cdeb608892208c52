"""What the demonstrations a policy was trained on say: their forces (for W1) and how they were processed.

:func:`demo_context` reads a dataset folder or a folder of raw episodes (or, for a shipped checkpoint whose
dataset is elsewhere, the facts it recorded); :func:`force_estimator_mismatch` says when rollout forces come
from another FEATS estimator than the demonstrations' did.
"""

from __future__ import annotations

import contextlib
import logging
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from farm_core.datasets.schema import STATE
from farm_core.errors import FarmError
from farm_core.eval.observation import DEFAULT_CAMERA_SIZE, ForceSource, WidthSource

log = logging.getLogger(__name__)

#: the tactile sensor's frame rate, the dataset clock (docs/design.md, "Time and rates")
TACTILE_RATE_HZ = 25.0


def _is_dataset(path: Path) -> bool:
    return (path / "dataset.zarr").is_dir() or (path.name.endswith(".zarr") and path.is_dir())


@dataclass
class DemoContext:
    """What a dataset (or a folder of raw episodes) says about its demonstrations.

    ``forces``: one normal-force trace (N, FEATS sign) per demonstration on the dataset clock; ``reason``
    says why there are none. ``dt_s``: the dataset step. ``force_source``/``width_source``: how the
    episodes were synchronised; ``camera_size``: the recorded wrist frame size; ``camera_zoom``: the
    centre zoom the dataset's wrist images were built with (``BuildConfig.camera_zoom``).
    """

    source: Path | None
    forces: list[npt.NDArray[np.float64]] = field(default_factory=list)
    reason: str | None = None
    dt_s: float = 1.0 / TACTILE_RATE_HZ
    force_source: ForceSource = "gt"
    width_source: WidthSource = "aruco"
    gripper_closed_below_m: float = 0.03
    camera_size: tuple[int, int] = DEFAULT_CAMERA_SIZE
    camera_zoom: float = 1.0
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


def _recorded_context(source: Path | None, recorded: Mapping[str, Any], reason: str) -> DemoContext:
    """A :class:`DemoContext` without forces from the facts a shipped checkpoint recorded."""
    ctx = DemoContext(source, reason=reason, task=recorded.get("task") or None)
    ctx.dt_s = float(recorded.get("dt_s", ctx.dt_s))
    ctx.force_source = "feats" if recorded.get("force_source") == "feats" else "gt"
    ctx.width_source = "gripper" if recorded.get("width_source") == "gripper" else "aruco"
    ctx.gripper_closed_below_m = float(recorded.get("gripper_closed_below_m", ctx.gripper_closed_below_m))
    ctx.camera_zoom = float(recorded.get("camera_zoom", 1.0))
    size = recorded.get("camera_size")
    if isinstance(size, (list, tuple)) and len(size) == 2:
        ctx.camera_size = (int(size[0]), int(size[1]))
    fe = recorded.get("force_estimator")
    ctx.force_estimator = dict(fe) if isinstance(fe, dict) else None
    return ctx


def demo_context(path: str | Path | None, recorded: Mapping[str, Any] | None = None) -> DemoContext:
    """Demonstration forces and preprocessing facts from a dataset folder or a folder of raw episodes.

    A dataset with ``force_z`` in its state gives that column per episode; one without (tactile-aware,
    vision-only) gives the force of its source episodes synchronised with the dataset's own parameters;
    raw episodes are synchronised with the default parameters. Never raises for missing data: ``forces``
    is then empty and ``reason`` says why. ``recorded``: the facts a shipped checkpoint stored about its
    dataset (:attr:`~farm_core.eval.checkpoints.CheckpointInfo.demonstrations`), used when ``path`` is None or missing.
    """
    if path is None:
        reason = "the checkpoint names no training dataset and no --demos folder was given"
        return _recorded_context(None, recorded, reason) if recorded else DemoContext(None, reason=reason)
    p = Path(path)
    if not p.exists():
        if recorded:
            reason = f"a shipped policy: its training dataset {p} is not on this machine (pass --demos for W1)"
            return _recorded_context(p, recorded, reason)
        return DemoContext(p, reason=f"demonstration folder {p} does not exist (moved or deleted?)")
    if _is_dataset(p):
        return _dataset_context(p)
    return _episodes_context(p)


def _dataset_context(p: Path) -> DemoContext:
    """:func:`demo_context` of a dataset folder."""
    from farm_core.datasets.store import open_dataset

    try:
        ds = open_dataset(p)
    except FarmError as err:
        return DemoContext(p, reason=f"cannot open dataset {p}: {err}")
    ctx = DemoContext(p, task=ds.task or None)
    ctx.dt_s = int(ds.sync.get("subsample", 1)) / TACTILE_RATE_HZ
    build = ds.attrs.get("build", {})
    ctx.gripper_closed_below_m = float(build.get("gripper_closed_below_m", 0.03))
    ctx.camera_zoom = float(build.get("camera_zoom", 1.0))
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


def _episodes_context(p: Path) -> DemoContext:
    """:func:`demo_context` of one recorded episode or a folder of them."""
    from farm_core.datasets.sync import SyncConfig
    from farm_core.recording.episode import iter_episode_dirs, read_meta

    folders = [p] if (p / "episode.json").is_file() else list(iter_episode_dirs(p))
    if not folders:
        return DemoContext(p, reason=f"{p} is neither a dataset nor a folder of recorded episodes")
    ctx = DemoContext(p)
    size = _camera_size(folders[0])
    if size is not None:
        ctx.camera_size = size
    seen_estimators: dict[tuple[Any, ...], dict[str, Any]] = {}
    for folder in folders:
        with contextlib.suppress(FarmError, OSError, ValueError):
            _recorded_force_estimator(read_meta(folder).derived, seen_estimators)
    ctx.force_estimator = _one_force_estimator(seen_estimators, p)
    ctx.forces, problems = _synced_forces(folders, SyncConfig())
    if not ctx.forces:
        ctx.reason = f"no force in the episodes under {p}: {'; '.join(problems)}"
    return ctx
