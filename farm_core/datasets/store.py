"""Reading and writing the training-dataset store (``dataset.zarr``, zarr v3) described in :mod:`schema`.

A dataset directory ``DIR`` holds ``DIR/dataset.zarr``::

    data/<feature>        one array per feature; first axis = synchronised step over all episodes
    meta/episode_ends     int64 (E,), exclusive end index of each episode (diffusion_policy replay buffer)
    attrs                 {"variant", "features", "stats", "sync", "task", "source_episodes", "format"}

Images are stored HxWx3 uint8, vectors float32. Writing goes to a temporary sibling folder that is renamed
into place when complete, so a failed build never leaves a half-written store and never touches another
dataset; an existing store is replaced only with ``overwrite=True``.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import uuid
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import zarr

from farm_core.datasets.schema import FeatureSpec, Stats, check_variant
from farm_core.errors import ConfigurationError, DataError

STORE_NAME = "dataset.zarr"
FORMAT = "farm-dataset/1"


@dataclass(frozen=True)
class StoreConfig:
    """Chunking of the store: steps per chunk for image and vector arrays."""

    image_chunk_steps: int = 64
    vector_chunk_steps: int = 4096


def store_path(path: str | Path) -> Path:
    """The ``dataset.zarr`` path for a dataset directory (or the store path itself)."""
    p = Path(path)
    return p if p.name.endswith(".zarr") else p / STORE_NAME


class _RunningStats:
    """Streaming min/max/mean/std per component (last axis), in float64."""

    def __init__(self, dim: int) -> None:
        self.n = 0
        self.sum = np.zeros(dim)
        self.sumsq = np.zeros(dim)
        self.min = np.full(dim, np.inf)
        self.max = np.full(dim, -np.inf)

    def update(self, values: npt.NDArray[np.float64]) -> None:
        flat = values.reshape(-1, values.shape[-1])
        if flat.shape[0] == 0:
            return
        self.n += flat.shape[0]
        self.sum += flat.sum(axis=0)
        self.sumsq += np.square(flat).sum(axis=0)
        self.min = np.minimum(self.min, flat.min(axis=0))
        self.max = np.maximum(self.max, flat.max(axis=0))

    def result(self) -> Stats:
        if self.n == 0:
            raise DataError("cannot compute statistics of an empty feature: the dataset has no steps")
        mean = self.sum / self.n
        var = np.maximum(self.sumsq / self.n - np.square(mean), 0.0)
        return Stats(
            min=[float(x) for x in self.min],
            max=[float(x) for x in self.max],
            mean=[float(x) for x in mean],
            std=[float(x) for x in np.sqrt(var)],
        )


def _as_stats_input(spec: FeatureSpec, values: npt.NDArray[Any]) -> npt.NDArray[np.float64]:
    if spec.kind == "image":
        return values.astype(np.float64) / 255.0  # per channel, in [0, 1] units
    return values.astype(np.float64)


def _check_episode(features: Mapping[str, FeatureSpec], episode: Mapping[str, npt.NDArray[Any]]) -> int:
    missing = [n for n in features if n not in episode]
    if missing:
        raise DataError(f"episode lacks feature(s) {', '.join(missing)}: rebuild it with every feature of the variant")
    lengths = {n: int(np.asarray(episode[n]).shape[0]) for n in features}
    if len(set(lengths.values())) != 1:
        raise DataError(f"episode features have different lengths {lengths}: synchronise them first")
    n = next(iter(lengths.values()))
    if n == 0:
        raise DataError("episode has no steps after synchronisation and trimming: record a longer episode")
    for name, spec in features.items():
        shape = tuple(np.asarray(episode[name]).shape[1:])
        if shape != tuple(spec.shape):
            raise DataError(f"feature {name}: step shape {shape} does not match the declared {tuple(spec.shape)}")
        if spec.kind == "image" and np.asarray(episode[name]).dtype != np.uint8:
            raise DataError(f"feature {name}: images must be uint8 HxWx3, got {np.asarray(episode[name]).dtype}")
    return n


class DatasetWriter:
    """Append episodes one by one into a new store; :meth:`close` computes statistics and publishes it.

    Use as a context manager: leaving the block with an exception removes the temporary store and leaves
    whatever was at ``path`` untouched.
    """

    def __init__(
        self,
        path: str | Path,
        variant: str,
        features: Mapping[str, FeatureSpec],
        *,
        task: str,
        sync: Mapping[str, Any] | None = None,
        overwrite: bool = False,
        config: StoreConfig | None = None,
        extra_attrs: Mapping[str, Any] | None = None,
    ) -> None:
        self.variant = check_variant(variant)
        self.features = dict(features)
        if not self.features:
            raise ConfigurationError("a dataset needs at least one feature")
        self.final_path = store_path(path)
        if self.final_path.exists() and not overwrite:
            raise DataError(
                f"{self.final_path} already exists: choose another --out folder or pass overwrite to replace it"
            )
        self.final_path.parent.mkdir(parents=True, exist_ok=True)
        self.tmp_path = self.final_path.with_name(f".{self.final_path.name}.tmp-{uuid.uuid4().hex[:8]}")
        self.overwrite = overwrite
        self.task = task
        self.sync = dict(sync or {})
        self.extra_attrs = dict(extra_attrs or {})
        self.config = config or StoreConfig()
        self._group = zarr.open_group(str(self.tmp_path), mode="w", zarr_format=3)
        data = self._group.require_group("data")
        self._arrays: dict[str, Any] = {}
        for name, spec in self.features.items():
            steps = self.config.image_chunk_steps if spec.kind == "image" else self.config.vector_chunk_steps
            dtype = np.uint8 if spec.kind == "image" else np.float32
            self._arrays[name] = data.create_array(
                name, shape=(0, *spec.shape), dtype=dtype, chunks=(steps, *spec.shape)
            )
        self._stats = {n: _RunningStats(int(s.shape[-1])) for n, s in self.features.items()}
        self._ends: list[int] = []
        self._sources: list[Any] = []
        self._closed = False

    @property
    def n_steps(self) -> int:
        return self._ends[-1] if self._ends else 0

    def append_episode(self, episode: Mapping[str, npt.NDArray[Any]], source: Any = None) -> int:
        """Append one synchronised episode ``{feature: (T, *shape)}``; returns its length T."""
        if self._closed:
            raise DataError("dataset writer is closed")
        n = _check_episode(self.features, episode)
        for name, spec in self.features.items():
            values = np.asarray(episode[name])
            arr = self._arrays[name]
            if spec.kind == "vector":
                values = values.astype(np.float32)
                if not np.all(np.isfinite(values)):
                    raise DataError(f"feature {name} has non-finite values in episode {source!r}")
            arr.append(values, axis=0)
            self._stats[name].update(_as_stats_input(spec, values))
        self._ends.append(self.n_steps + n)
        self._sources.append(source)
        return n

    def close(self) -> Path:
        """Write ``meta/episode_ends`` and the attrs, then move the store into place; returns its path."""
        if self._closed:
            return self.final_path
        if not self._ends:
            raise DataError("no episodes were added to the dataset")
        stats = {n: asdict(rs.result()) for n, rs in self._stats.items()}
        self._group.create_array("meta/episode_ends", data=np.asarray(self._ends, dtype=np.int64))
        self._group.attrs.update(
            {
                "format": FORMAT,
                "variant": self.variant,
                "features": {n: s.to_dict() for n, s in self.features.items()},
                "stats": stats,
                "sync": self.sync,
                "task": self.task,
                "source_episodes": self._sources,
                **self.extra_attrs,
            }
        )
        self._closed = True
        if self.final_path.exists():
            trash = self.final_path.with_name(f".{self.final_path.name}.old-{uuid.uuid4().hex[:8]}")
            os.replace(self.final_path, trash)
            os.replace(self.tmp_path, self.final_path)
            shutil.rmtree(trash, ignore_errors=True)
        else:
            os.replace(self.tmp_path, self.final_path)
        return self.final_path

    def abort(self) -> None:
        """Drop the temporary store; the final path is left as it was."""
        self._closed = True
        with contextlib.suppress(FileNotFoundError):
            shutil.rmtree(self.tmp_path)

    def __enter__(self) -> DatasetWriter:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: Any) -> None:
        if exc_type is not None:
            self.abort()
        else:
            self.close()


def write_dataset(
    path: str | Path,
    variant: str,
    features: Mapping[str, FeatureSpec],
    episodes: Sequence[Mapping[str, npt.NDArray[Any]]],
    *,
    task: str,
    sync: Mapping[str, Any] | None = None,
    source_episodes: Sequence[Any] | None = None,
    overwrite: bool = False,
    config: StoreConfig | None = None,
) -> Path:
    """Write a whole dataset from in-memory episodes; returns the ``dataset.zarr`` path."""
    sources = list(source_episodes) if source_episodes is not None else [None] * len(episodes)
    if len(sources) != len(episodes):
        raise ConfigurationError("source_episodes must have one entry per episode")
    with DatasetWriter(path, variant, features, task=task, sync=sync, overwrite=overwrite, config=config) as w:
        for ep, src in zip(episodes, sources, strict=True):
            w.append_episode(ep, source=src)
    return w.final_path


@dataclass
class DatasetStore:
    """An opened store: metadata plus lazy access to the arrays."""

    path: Path
    variant: str
    features: dict[str, FeatureSpec]
    stats: dict[str, Stats]
    sync: dict[str, Any]
    task: str
    source_episodes: list[Any]
    episode_ends: npt.NDArray[np.int64]
    attrs: dict[str, Any] = field(default_factory=dict)
    _group: Any = None

    @property
    def n_episodes(self) -> int:
        return int(self.episode_ends.shape[0])

    @property
    def n_steps(self) -> int:
        return int(self.episode_ends[-1]) if self.n_episodes else 0

    def episode_starts(self) -> npt.NDArray[np.int64]:
        return np.concatenate([[0], self.episode_ends[:-1]]).astype(np.int64)

    def array(self, name: str) -> Any:
        """The zarr array of feature ``name`` (lazy)."""
        if name not in self.features:
            raise DataError(f"dataset {self.path} has no feature '{name}' (has {', '.join(self.features)})")
        return self._group["data"][name]

    def load(self, name: str) -> npt.NDArray[Any]:
        """Feature ``name`` for all steps, in memory."""
        return np.asarray(self.array(name)[:])

    def episode(self, index: int) -> dict[str, npt.NDArray[Any]]:
        """Every feature of episode ``index`` in memory."""
        if not 0 <= index < self.n_episodes:
            raise DataError(f"episode {index} out of range (dataset has {self.n_episodes})")
        start = int(self.episode_starts()[index])
        end = int(self.episode_ends[index])
        return {n: np.asarray(self.array(n)[start:end]) for n in self.features}


def open_dataset(path: str | Path) -> DatasetStore:
    """Open a dataset directory (or its ``dataset.zarr``) read-only and validate its layout."""
    sp = store_path(path)
    if not sp.is_dir():
        raise DataError(f"no dataset store at {sp}: build one with `farm dataset build`")
    try:
        group: Any = zarr.open_group(str(sp), mode="r")
        attrs: dict[str, Any] = dict(group.attrs)
        ends = np.asarray(group["meta/episode_ends"][:], dtype=np.int64)
    except (KeyError, FileNotFoundError, ValueError) as err:
        raise DataError(f"{sp} is not a complete FARM dataset store ({err}): rebuild it") from err
    for key in ("variant", "features", "stats"):
        if key not in attrs:
            raise DataError(f"{sp}: attrs lack '{key}': rebuild the dataset")
    features = {n: FeatureSpec.from_dict(d) for n, d in attrs["features"].items()}
    stats = {n: Stats(**d) for n, d in attrs["stats"].items()}
    if ends.ndim != 1 or (ends.size and (np.any(np.diff(ends) <= 0) or ends[0] <= 0)):
        raise DataError(f"{sp}: meta/episode_ends is not strictly increasing: rebuild the dataset")
    data: Any = group["data"]
    for name in features:
        if name not in data:
            raise DataError(f"{sp}: data/{name} is missing: rebuild the dataset")
        n = data[name].shape[0]
        if ends.size and n != int(ends[-1]):
            raise DataError(f"{sp}: data/{name} has {n} steps but episode_ends says {int(ends[-1])}")
    return DatasetStore(
        path=sp,
        variant=str(attrs["variant"]),
        features=features,
        stats=stats,
        sync=dict(attrs.get("sync", {})),
        task=str(attrs.get("task", "")),
        source_episodes=list(attrs.get("source_episodes", [])),
        episode_ends=ends,
        attrs=attrs,
        _group=group,
    )
