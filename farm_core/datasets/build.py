"""Training datasets per policy variant from raw episodes (``farm dataset build``).

Each episode is synchronised to the tactile clock (:mod:`farm_core.datasets.sync`) and turned into the
features of :func:`farm_core.datasets.schema.variant_schema`:

- ``observation.image``: the wrist frame nearest each tactile frame, its centre zoomed by ``camera_zoom``
  (1: the whole frame) and resized to 96x96 (``INTER_AREA``; :func:`farm_core.datasets.images.wrist_image`),
  HxWx3 uint8 RGB;
- ``observation.force_image`` (farm): :func:`farm_core.force.force_image.force_image` of the FEATS grid;
- ``observation.tactile_image`` (tactile-aware): the raw GelSight frame resized to 96x96;
- ``observation.state``: the components of :data:`schema.STATE_NAMES` — ``force_z`` (total normal force,
  N, negative when pressing), ``width`` (m), ``gripper_closed`` (1.0 when ``width < gripper_closed_below_m``,
  vision-only), position (m) and 6D rotation;
- ``action``: the components of :data:`schema.ACTION_NAMES` taken from the **next** synchronised step
  (the action at step t is the state at t+1; the last step repeats itself) — target pose, width and force.

Bad input fails with :class:`DataError` before anything is written: episodes of different tasks, a variant
whose features the episodes lack, a damaged MCAP. The output is written atomically (see
:mod:`farm_core.datasets.store`); the raw episodes are only read.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from farm_core.datasets.images import check_camera_zoom, resize_area, wrist_image
from farm_core.datasets.schema import (
    ACTION,
    ACTION_NAMES,
    FORCE_IMAGE,
    IMAGE,
    IMAGE_SIZE,
    STATE,
    STATE_NAMES,
    TACTILE_IMAGE,
    FeatureSpec,
    Variant,
    check_variant,
    variant_schema,
)
from farm_core.datasets.store import DatasetWriter
from farm_core.datasets.sync import SyncConfig, SyncedEpisode, synchronize
from farm_core.errors import ConfigurationError, DataError
from farm_core.recording import channels as ch
from farm_core.recording.episode import EpisodeMeta, iter_episode_dirs, read_meta
from farm_core.recording.reader import EpisodeData, read_episode

log = logging.getLogger(__name__)

FORCE_VARIANTS: tuple[Variant, ...] = ("farm", "force-aware")


@dataclass(frozen=True)
class BuildConfig:
    """Dataset build parameters (stored in the dataset attrs with the sync parameters).

    ``gripper_closed_below_m``: vision-only binary gripper threshold on the grip width;
    ``include_incomplete``: also use episodes interrupted by a crash (their readable part);
    ``image_size``: side of the square image features; ``camera_zoom``: the wrist image shows the central
    ``1/camera_zoom`` of the frame's width and height (1: the whole frame), so that a small object spans
    more of the policy's pixels; deployment zooms its frames by the value the dataset records.
    """

    sync: SyncConfig = field(default_factory=SyncConfig)
    image_size: int = IMAGE_SIZE
    camera_zoom: float = 1.0
    gripper_closed_below_m: float = 0.03
    include_incomplete: bool = False
    overwrite: bool = False

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["sync"] = self.sync.to_dict()
        return d


@dataclass
class BuildResult:
    path: Path
    variant: str
    task: str
    n_episodes: int
    n_steps: int
    episodes: list[dict[str, Any]]
    skipped: list[dict[str, Any]]

    def to_dict(self) -> dict[str, Any]:
        return {
            "path": str(self.path),
            "variant": self.variant,
            "task": self.task,
            "n_episodes": self.n_episodes,
            "n_steps": self.n_steps,
            "episodes": self.episodes,
            "skipped": self.skipped,
        }


def _force_image_fn() -> Callable[[npt.NDArray[Any]], npt.NDArray[np.uint8]]:
    try:
        from farm_core.force.force_image import force_image
    except ImportError as err:  # pragma: no cover - the force package is part of the project
        raise DataError(f"the farm variant needs farm_core.force.force_image ({err})") from err
    return force_image


def components(synced: SyncedEpisode, variant: Variant, cfg: BuildConfig) -> dict[str, npt.NDArray[np.float64]]:
    """Per-step named components (T,) from which state and action are assembled."""
    comp: dict[str, npt.NDArray[np.float64]] = {}
    pose9 = synced.pose9
    for j, name in enumerate(("x", "y", "z", "r00", "r10", "r20", "r01", "r11", "r21")):
        comp[name] = pose9[:, j]
    comp["width"] = synced.width_m
    comp["gripper_closed"] = (synced.width_m < cfg.gripper_closed_below_m).astype(np.float64)
    if synced.force_z_n is not None:
        comp["force_z"] = synced.force_z_n
    needed = set(STATE_NAMES[variant]) | set(ACTION_NAMES[variant])
    missing = sorted(needed - set(comp))
    if missing:
        raise DataError(f"variant {variant} needs {', '.join(missing)} which the episode lacks")
    return comp


def episode_features(
    ep: EpisodeData, synced: SyncedEpisode, variant: Variant, cfg: BuildConfig
) -> dict[str, npt.NDArray[Any]]:
    """The dataset features of one synchronised episode (see the module docstring)."""
    size = cfg.image_size
    out: dict[str, npt.NDArray[Any]] = {}
    comp = components(synced, variant, cfg)
    state = np.stack([comp[n] for n in STATE_NAMES[variant]], axis=1)
    action_now = np.stack([comp[n] for n in ACTION_NAMES[variant]], axis=1)
    action = np.concatenate([action_now[1:], action_now[-1:]], axis=0)  # next synchronised state
    out[STATE] = state.astype(np.float32)
    out[ACTION] = action.astype(np.float32)
    if synced.camera_index is None:
        raise DataError("synchronisation ran without the camera")
    cam = ep.stream(ch.TOPIC_CAMERA)
    out[IMAGE] = np.stack([wrist_image(cam.image(int(i)), size, cfg.camera_zoom) for i in synced.camera_index])
    if variant == "farm":
        if synced.force_grid_n is None:
            raise DataError("the farm variant needs the FEATS force grid")
        fi = _force_image_fn()
        out[FORCE_IMAGE] = np.stack([resize_area(fi(g), size) for g in synced.force_grid_n])
    if variant == "tactile-aware":
        tac = ep.stream(ch.TOPIC_TACTILE)
        out[TACTILE_IMAGE] = np.stack([resize_area(tac.image(int(i)), size) for i in synced.tactile_index])
    return out


def select_episodes(
    episodes: str | Path | Sequence[str | Path], cfg: BuildConfig
) -> tuple[list[tuple[Path, EpisodeMeta]], list[dict[str, Any]]]:
    """Episode folders to use (a folder of episodes, one episode folder, or a list) and those skipped."""
    folders: list[Path] = []
    if isinstance(episodes, str | Path):
        root = Path(episodes)
        if (root / "episode.json").is_file():
            folders = [root]
        else:
            folders = list(iter_episode_dirs(root))
            if not folders:
                raise DataError(f"no recorded episodes under {root}: record some with `farm record`")
    else:
        folders = [Path(p) for p in episodes]
    use: list[tuple[Path, EpisodeMeta]] = []
    skipped: list[dict[str, Any]] = []
    for f in folders:
        meta = read_meta(f)
        ok = meta.status == "complete" or (cfg.include_incomplete and meta.status in ("incomplete", "recording"))
        if ok:
            use.append((f, meta))
        else:
            skipped.append({"episode": str(f), "status": meta.status, "reason": f"status {meta.status}"})
    if not use:
        raise DataError(f"none of the {len(folders)} episode(s) is complete: nothing to build")
    return use, skipped


def _one_task(use: list[tuple[Path, EpisodeMeta]]) -> str:
    """The one task of the episodes in ``use``; raises :class:`DataError` when they are of several."""
    tasks = sorted({m.task for _, m in use})
    if len(tasks) != 1:
        by_task = {t: [f.name for f, m in use if m.task == t] for t in tasks}
        raise DataError(
            f"episodes of different tasks {by_task} cannot form one dataset: build one dataset per task "
            "(pass a folder, or a list of episode folders, of one task)"
        )
    return tasks[0]


def _dataset_features(variant: Variant, image_size: int) -> dict[str, FeatureSpec]:
    """The features of ``variant``'s schema, with its images ``image_size`` pixels square."""
    features = dict(variant_schema(variant).features)
    if image_size != IMAGE_SIZE:
        for name, spec in list(features.items()):
            if spec.kind == "image":
                features[name] = FeatureSpec(name, "image", (image_size, image_size, 3))
    return features


def _check_force(ep: EpisodeData, folder: Path, variant: Variant, sync_cfg: SyncConfig) -> None:
    """Raise :class:`DataError` when ``variant`` needs force and episode ``ep`` has no stream of it that
    ``sync_cfg.force_source`` accepts."""
    has_force = ep.has(ch.TOPIC_FORCE) or (sync_cfg.force_source != "feats" and ep.has(ch.TOPIC_FORCE_GT))
    if variant in FORCE_VARIANTS and not has_force:
        raise DataError(
            f"variant {variant} needs force, but episode {folder} has no force stream ({ch.TOPIC_FORCE}"
            f"{'' if sync_cfg.force_source == 'feats' else ' or ' + ch.TOPIC_FORCE_GT}): record with the "
            "FEATS estimator or choose the tactile-aware or vision-only variant"
        )


def _append_episode(
    writer: DatasetWriter, folder: Path, meta: EpisodeMeta, variant: Variant, cfg: BuildConfig
) -> dict[str, Any]:
    """Read, synchronise and append the episode in ``folder`` to ``writer``, its provenance with it; returns
    the episode's report (steps written, the synchronisation's report, the streams used)."""
    ep = read_episode(folder)
    _check_force(ep, folder, variant, cfg.sync)
    synced = synchronize(ep, cfg.sync, need_camera=True)
    feats = episode_features(ep, synced, variant, cfg)
    n = writer.append_episode(
        feats,
        source={
            "episode_id": meta.episode_id,
            "path": str(folder.resolve()),
            "status": meta.status,
            "operator": meta.operator,
            "steps": len(synced),
            "sources": synced.sources,
            # what computed the recorded force and width (the estimator's weights and digests)
            "derived": meta.derived,
        },
    )
    return {"episode": meta.episode_id, "steps": n, **synced.report, "sources": synced.sources}


def build_dataset(
    variant: str,
    episodes: str | Path | Sequence[str | Path],
    out: str | Path,
    config: BuildConfig | None = None,
    progress: Callable[[str], None] | None = None,
    on_episode: Callable[[int, int], None] | None = None,
) -> BuildResult:
    """Build the ``variant`` dataset from ``episodes`` into ``out/dataset.zarr`` (see the module docstring);
    ``on_episode(done, total)`` is called as each episode has been written."""
    cfg = config or BuildConfig()
    v = check_variant(variant)
    check_camera_zoom(cfg.camera_zoom)
    if cfg.image_size < 8:
        raise ConfigurationError("BuildConfig.image_size must be >= 8")
    use, skipped = select_episodes(episodes, cfg)
    task = _one_task(use)
    # a failing episode aborts the build: the temporary store is removed and nothing is published
    reports: list[dict[str, Any]] = []
    with DatasetWriter(
        out,
        v,
        _dataset_features(v, cfg.image_size),
        task=task,
        sync=cfg.sync.to_dict(),
        overwrite=cfg.overwrite,
        extra_attrs={"build": {k: val for k, val in cfg.to_dict().items() if k != "sync"}},
    ) as writer:
        for i, (folder, meta) in enumerate(use):
            if progress:
                progress(f"[{i + 1}/{len(use)}] {folder.name}: reading and synchronising")
            reports.append(_append_episode(writer, folder, meta, v, cfg))
            if on_episode:
                on_episode(i + 1, len(use))
        path = writer.close()
    return BuildResult(
        path=path.parent,
        variant=v,
        task=task,
        n_episodes=len(reports),
        n_steps=sum(r["steps"] for r in reports),
        episodes=reports,
        skipped=skipped,
    )
