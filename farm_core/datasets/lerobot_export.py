"""Export a FARM dataset store to the LeRobotDataset v3.0 layout (``farm dataset export-lerobot``).

Layout written (one chunk, one file each; every path follows the templates in ``meta/info.json``)::

    meta/info.json                         codebase_version "v3.0", fps, totals, path templates, features
    meta/stats.json                        {feature: {min, max, mean, std, count}} (images: (3, 1, 1) per channel)
    meta/tasks.parquet                     index "task" (the task text) -> task_index
    meta/episodes/chunk-000/file-000.parquet   one row per episode: episode_index, tasks, length,
                                           dataset_from_index/_to_index, data/, videos/<key>/ and
                                           meta/episodes/ chunk and file indices, video timestamps, stats/
    data/chunk-000/file-000.parquet        one row per frame: vectors + timestamp, frame_index,
                                           episode_index, index, task_index
    videos/<key>/chunk-000/file-000.mp4    image features as H.264 yuv420p video, episodes concatenated

``fps`` is the synchronised rate (the tactile 25 Hz divided by the sync subsampling); frame timestamps are
``frame_index / fps``. Written into a temporary folder and renamed into place.
"""

from __future__ import annotations

import json
import os
import shutil
import uuid
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import pyarrow as pa
import pyarrow.parquet as pq

from farm_core.datasets.schema import Stats
from farm_core.datasets.store import DatasetStore, open_dataset
from farm_core.errors import ConfigurationError, DataError

CODEBASE_VERSION = "v3.0"
CHUNKS_SIZE = 1000
DATA_FILES_SIZE_MB = 100
VIDEO_FILES_SIZE_MB = 200
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
EPISODES_PATH = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
TACTILE_RATE_HZ = 25.0


@dataclass(frozen=True)
class ExportConfig:
    """Video encoding: ``crf`` (H.264 quality, lower is better), ``gop`` (keyframe interval, small for fast
    random access as LeRobot does), ``fps`` (None: 25 Hz / the dataset's sync subsampling)."""

    codec: str = "libx264"
    crf: int = 18
    gop: int = 2
    fps: float | None = None
    robot_type: str = "farm-umi"
    overwrite: bool = False


def _pandas_metadata(index_name: str, columns: list[tuple[str, str, str]]) -> bytes:
    """The ``pandas`` schema metadata that makes ``pd.read_parquet`` restore ``index_name`` as the index."""
    meta = {
        "index_columns": [index_name],
        "column_indexes": [
            {"name": None, "field_name": None, "pandas_type": "unicode", "numpy_type": "object", "metadata": None}
        ],
        "columns": [
            {"name": n, "field_name": n, "pandas_type": pt, "numpy_type": nt, "metadata": None} for n, pt, nt in columns
        ],
        "creator": {"library": "pyarrow", "version": pa.__version__},
        "pandas_version": "2.2.3",
    }
    return json.dumps(meta).encode()


def _video_feature(h: int, w: int, fps: float, codec: str) -> dict[str, Any]:
    return {
        "dtype": "video",
        "shape": [h, w, 3],
        "names": ["height", "width", "channels"],
        "info": {
            "video.height": h,
            "video.width": w,
            "video.codec": "h264" if codec == "libx264" else codec,
            "video.pix_fmt": "yuv420p",
            "video.is_depth_map": False,
            "video.fps": fps,
            "video.channels": 3,
            "has_audio": False,
        },
    }


def _scalar_feature(dtype: str) -> dict[str, Any]:
    return {"dtype": dtype, "shape": [1], "names": None}


def _stats_json(spec_kind: str, st: Stats, count: int) -> dict[str, Any]:
    def shape(v: list[float]) -> Any:
        return [[[x]] for x in v] if spec_kind == "image" else list(v)

    return {
        "min": shape(st.min),
        "max": shape(st.max),
        "mean": shape(st.mean),
        "std": shape(st.std),
        "count": [int(count)],
    }


def _vector_stats(values: npt.NDArray[Any]) -> dict[str, list[float]]:
    v = np.asarray(values, dtype=np.float64).reshape(values.shape[0], -1)
    return {
        "min": v.min(0).tolist(),
        "max": v.max(0).tolist(),
        "mean": v.mean(0).tolist(),
        "std": v.std(0).tolist(),
        "count": [int(v.shape[0])],
    }


def _image_stats(frames: npt.NDArray[np.uint8]) -> dict[str, Any]:
    px = frames.reshape(-1, 3).astype(np.float64) / 255.0
    return {
        "min": [[[x]] for x in px.min(0)],
        "max": [[[x]] for x in px.max(0)],
        "mean": [[[x]] for x in px.mean(0)],
        "std": [[[x]] for x in px.std(0)],
        "count": [int(frames.shape[0])],
    }


def _write_video(path: Path, frames: npt.NDArray[np.uint8], fps: float, cfg: ExportConfig) -> None:
    import imageio_ffmpeg

    h, w = int(frames.shape[1]), int(frames.shape[2])
    path.parent.mkdir(parents=True, exist_ok=True)
    writer = imageio_ffmpeg.write_frames(
        str(path),
        (w, h),
        fps=fps,
        codec=cfg.codec,
        pix_fmt_in="rgb24",
        pix_fmt_out="yuv420p",
        macro_block_size=1,
        output_params=["-crf", str(cfg.crf), "-g", str(cfg.gop)],
    )
    writer.send(None)
    try:
        for f in frames:
            writer.send(np.ascontiguousarray(f))
    finally:
        writer.close()


def export_lerobot(dataset: str | Path, out: str | Path, config: ExportConfig | None = None) -> dict[str, Any]:
    """Write the LeRobotDataset v3.0 layout of ``dataset`` into ``out``; returns a summary."""
    cfg = config or ExportConfig()
    ds: DatasetStore = open_dataset(dataset)
    out_path = Path(out)
    dst = out_path.resolve()
    for src in {Path(dataset).resolve(), Path(ds.path).resolve()}:  # the folder named and the store in it
        if dst == src or dst in src.parents or src in dst.parents:
            raise DataError(f"--out {out_path} overlaps the dataset {dataset}: export next to it, not into or over it")
    if out_path.exists() and any(out_path.iterdir()):
        if not cfg.overwrite:
            raise DataError(f"{out_path} exists and is not empty: choose another --out or pass --overwrite")
        if not (out_path / "meta" / "info.json").is_file():
            raise DataError(
                f"{out_path} is not a LeRobot export (no meta/info.json): --overwrite replaces only an earlier "
                "export; choose another --out"
            )
    if ds.n_episodes == 0:
        raise DataError(f"dataset {ds.path} has no episodes")
    subsample = int(ds.sync.get("subsample", 1) or 1)
    fps = float(cfg.fps) if cfg.fps else TACTILE_RATE_HZ / subsample
    if fps <= 0:
        raise ConfigurationError("export fps must be > 0")
    tmp = out_path.with_name(f".{out_path.name}.tmp-{uuid.uuid4().hex[:8]}")
    tmp.mkdir(parents=True)
    try:
        summary = _export_into(ds, tmp, fps, cfg)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    # the earlier export is deleted only once the new one is in its place
    old = out_path.with_name(f".{out_path.name}.old-{uuid.uuid4().hex[:8]}") if out_path.exists() else None
    if old is not None:
        os.replace(out_path, old)
    try:
        os.replace(tmp, out_path)
    except BaseException:
        if old is not None:  # the earlier export goes back where it was
            os.replace(old, out_path)
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)
    summary["path"] = str(out_path)
    return summary


@dataclass(frozen=True)
class _FrameIndex:
    """The per-frame bookkeeping columns of an export: where each episode starts and ends in the dataset's
    frames, and each frame's episode, position in its episode and timestamp (``frame_index / fps``)."""

    starts: npt.NDArray[np.int64]
    ends: npt.NDArray[np.int64]
    episode_index: npt.NDArray[np.int64]
    frame_index: npt.NDArray[np.int64]
    timestamp: npt.NDArray[np.float32]

    @property
    def lengths(self) -> npt.NDArray[np.int64]:
        """Frames per episode."""
        return self.ends - self.starts

    def bookkeeping(self) -> tuple[tuple[str, npt.NDArray[Any]], ...]:
        """The columns that carry statistics per episode, in the order they are written."""
        return (("timestamp", self.timestamp), ("frame_index", self.frame_index), ("episode_index", self.episode_index))


def _frame_index(ds: DatasetStore, fps: float) -> _FrameIndex:
    """The :class:`_FrameIndex` of ``ds`` at ``fps`` frames per second."""
    starts = ds.episode_starts()
    ends = ds.episode_ends
    lengths = ends - starts
    frame_index = np.concatenate([np.arange(int(k), dtype=np.int64) for k in lengths])
    return _FrameIndex(
        starts=starts,
        ends=ends,
        episode_index=np.repeat(np.arange(ds.n_episodes, dtype=np.int64), lengths),
        frame_index=frame_index,
        timestamp=(frame_index / fps).astype(np.float32),
    )


def _features_json(
    ds: DatasetStore, image_keys: list[str], vector_keys: list[str], fps: float, cfg: ExportConfig
) -> dict[str, Any]:
    """``info.json``'s ``features``: images as videos, vectors as float32 with their names, then the
    bookkeeping scalars."""
    features: dict[str, Any] = {}
    for k in image_keys:
        h, w = ds.features[k].shape[:2]
        features[k] = _video_feature(int(h), int(w), fps, cfg.codec)
    for k in vector_keys:
        spec = ds.features[k]
        features[k] = {"dtype": "float32", "shape": [int(spec.shape[0])], "names": list(spec.names) or None}
    for k, dt in (
        ("timestamp", "float32"),
        ("frame_index", "int64"),
        ("episode_index", "int64"),
        ("index", "int64"),
        ("task_index", "int64"),
    ):
        features[k] = _scalar_feature(dt)
    return features


def _write_data(
    ds: DatasetStore, root: Path, vector_keys: list[str], idx: _FrameIndex
) -> dict[str, npt.NDArray[np.float32]]:
    """Write ``data/chunk-000/file-000.parquet`` (one row per frame: the vectors and the bookkeeping
    columns); returns the vectors as float32, loaded once for the per-episode statistics."""
    n = ds.n_steps
    cols: dict[str, pa.Array] = {}
    vectors: dict[str, npt.NDArray[np.float32]] = {}
    for k in vector_keys:
        v = ds.load(k).astype(np.float32)
        vectors[k] = v
        d = v.shape[1]
        cols[k] = pa.FixedSizeListArray.from_arrays(pa.array(v.reshape(-1), type=pa.float32()), d)
    cols["timestamp"] = pa.array(idx.timestamp, type=pa.float32())
    cols["frame_index"] = pa.array(idx.frame_index, type=pa.int64())
    cols["episode_index"] = pa.array(idx.episode_index, type=pa.int64())
    cols["index"] = pa.array(np.arange(n, dtype=np.int64), type=pa.int64())
    cols["task_index"] = pa.array(np.zeros(n, dtype=np.int64), type=pa.int64())
    data_rel = DATA_PATH.format(chunk_index=0, file_index=0)
    (root / data_rel).parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(pa.table(cols), root / data_rel)
    return vectors


def _write_tasks(root: Path, task: str) -> None:
    """Write ``meta/tasks.parquet``: the one task's text as the pandas index ``task``, column ``task_index``."""
    tasks = pa.table({"task_index": pa.array([0], type=pa.int64()), "task": pa.array([task], type=pa.string())})
    tasks = tasks.replace_schema_metadata(
        {b"pandas": _pandas_metadata("task", [("task_index", "int64", "int64"), ("task", "unicode", "object")])}
    )
    (root / "meta").mkdir(parents=True, exist_ok=True)
    pq.write_table(tasks, root / "meta" / "tasks.parquet")


def _episode_index_columns(
    n_episodes: int, task: str, image_keys: list[str], idx: _FrameIndex, fps: float
) -> dict[str, Any]:
    """The episodes table's columns before the statistics: length, task, frame range, and the chunk and
    file (all 0) and video timestamps each episode is found at."""
    zeros = np.zeros(n_episodes, np.int64)
    cols: dict[str, Any] = {
        "episode_index": pa.array(np.arange(n_episodes, dtype=np.int64)),
        "tasks": pa.array([[task]] * n_episodes, type=pa.list_(pa.string())),
        "length": pa.array(idx.lengths.astype(np.int64)),
        "data/chunk_index": pa.array(zeros),
        "data/file_index": pa.array(zeros),
        "dataset_from_index": pa.array(idx.starts.astype(np.int64)),
        "dataset_to_index": pa.array(idx.ends.astype(np.int64)),
    }
    for k in image_keys:
        cols[f"videos/{k}/chunk_index"] = pa.array(zeros)
        cols[f"videos/{k}/file_index"] = pa.array(zeros)
        cols[f"videos/{k}/from_timestamp"] = pa.array((idx.starts / fps).astype(np.float64))
        cols[f"videos/{k}/to_timestamp"] = pa.array((idx.ends / fps).astype(np.float64))
    cols["meta/episodes/chunk_index"] = pa.array(zeros)
    cols["meta/episodes/file_index"] = pa.array(zeros)
    return cols


def _episode_stats_columns(
    ds: DatasetStore,
    image_keys: list[str],
    vectors: dict[str, npt.NDArray[np.float32]],
    idx: _FrameIndex,
) -> dict[str, Any]:
    """The episodes table's ``stats/<feature>/<stat>`` columns: min, max, mean, std (flattened float64
    lists) and count of every vector, image and bookkeeping feature, per episode."""
    per_ep_stats: dict[str, list[dict[str, Any]]] = {}
    for e in range(ds.n_episodes):
        s, t = int(idx.starts[e]), int(idx.ends[e])
        for k, v in vectors.items():
            per_ep_stats.setdefault(k, []).append(_vector_stats(v[s:t]))
        for k in image_keys:
            per_ep_stats.setdefault(k, []).append(_image_stats(np.asarray(ds.array(k)[s:t])))
        for k, arr in idx.bookkeeping():
            per_ep_stats.setdefault(k, []).append(_vector_stats(arr[s:t].reshape(-1, 1)))
    cols: dict[str, Any] = {}
    for k, rows in per_ep_stats.items():
        for stat in ("min", "max", "mean", "std", "count"):
            vals = [r[stat] for r in rows]
            if stat == "count":
                cols[f"stats/{k}/{stat}"] = pa.array(vals, type=pa.list_(pa.int64()))
            else:
                flat = [np.asarray(v, dtype=np.float64).reshape(-1).tolist() for v in vals]
                cols[f"stats/{k}/{stat}"] = pa.array(flat, type=pa.list_(pa.float64()))
    return cols


def _write_episodes(
    ds: DatasetStore,
    root: Path,
    task: str,
    image_keys: list[str],
    vectors: dict[str, npt.NDArray[np.float32]],
    idx: _FrameIndex,
    fps: float,
) -> None:
    """Write ``meta/episodes/chunk-000/file-000.parquet``: one row per episode, its index columns then its
    statistics."""
    ep_cols = _episode_index_columns(ds.n_episodes, task, image_keys, idx, fps)
    ep_cols.update(_episode_stats_columns(ds, image_keys, vectors, idx))
    ep_rel = EPISODES_PATH.format(chunk_index=0, file_index=0)
    (root / ep_rel).parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(pa.table(ep_cols), root / ep_rel)


def _write_stats(ds: DatasetStore, root: Path, keys: list[str], idx: _FrameIndex) -> None:
    """Write ``meta/stats.json``: the whole dataset's statistics (images per channel as (3, 1, 1)), the
    features' from the store, the bookkeeping columns' computed here."""
    n = ds.n_steps
    stats: dict[str, Any] = {}
    for k in keys:
        stats[k] = _stats_json(ds.features[k].kind, ds.stats[k], n)
    for k, arr in idx.bookkeeping():
        stats[k] = _vector_stats(arr.reshape(-1, 1))
    stats["index"] = _vector_stats(np.arange(n).reshape(-1, 1))
    stats["task_index"] = _vector_stats(np.zeros((n, 1)))
    (root / "meta" / "stats.json").write_text(json.dumps(stats, indent=2))


def _write_info(
    ds: DatasetStore, root: Path, task: str, features: dict[str, Any], has_videos: bool, fps: float, cfg: ExportConfig
) -> None:
    """Write ``meta/info.json``: version, totals, path templates, features, and FARM's own provenance
    under ``farm``."""
    info = {
        "codebase_version": CODEBASE_VERSION,
        "robot_type": cfg.robot_type,
        "total_episodes": int(ds.n_episodes),
        "total_frames": int(ds.n_steps),
        "total_tasks": 1,
        "chunks_size": CHUNKS_SIZE,
        "data_files_size_in_mb": DATA_FILES_SIZE_MB,
        "video_files_size_in_mb": VIDEO_FILES_SIZE_MB,
        "fps": fps,
        "splits": {"train": f"0:{ds.n_episodes}"},
        "data_path": DATA_PATH,
        "video_path": VIDEO_PATH if has_videos else None,
        "features": features,
        "farm": {"variant": ds.variant, "task": task, "sync": ds.sync, "source_dataset": str(ds.path)},
    }
    (root / "meta" / "info.json").write_text(json.dumps(info, indent=2))


def _export_into(ds: DatasetStore, root: Path, fps: float, cfg: ExportConfig) -> dict[str, Any]:
    """Write every file of the export of ``ds`` under ``root`` (data, videos, tasks, episodes, stats, info);
    returns the summary without its ``path``."""
    idx = _frame_index(ds, fps)
    task = ds.task or "default"
    image_keys = [k for k, s in ds.features.items() if s.kind == "image"]
    vector_keys = [k for k, s in ds.features.items() if s.kind == "vector"]
    features = _features_json(ds, image_keys, vector_keys, fps, cfg)
    vectors = _write_data(ds, root, vector_keys, idx)
    for k in image_keys:
        frames = ds.load(k)
        _write_video(root / VIDEO_PATH.format(video_key=k, chunk_index=0, file_index=0), frames, fps, cfg)
    _write_tasks(root, task)
    _write_episodes(ds, root, task, image_keys, vectors, idx, fps)
    _write_stats(ds, root, image_keys + vector_keys, idx)
    _write_info(ds, root, task, features, bool(image_keys), fps, cfg)
    return {
        "codebase_version": CODEBASE_VERSION,
        "episodes": int(ds.n_episodes),
        "frames": int(ds.n_steps),
        "fps": fps,
        "videos": image_keys,
        "variant": ds.variant,
        "task": task,
    }


def verify_with_lerobot(
    root: str | Path, python: str | Path, backend: str = "torchcodec", timeout_s: float = 600
) -> dict[str, Any]:
    """Load the export at ``root`` with the ``lerobot`` package of interpreter ``python`` (a separate
    environment, see :mod:`farm_core.datasets.lerobot_verify`); returns what it read, or raises DataError."""
    import subprocess

    script = Path(__file__).with_name("lerobot_verify.py")
    try:
        proc = subprocess.run(
            [str(python), str(script), str(root), backend], capture_output=True, text=True, timeout=timeout_s
        )
    except (OSError, subprocess.TimeoutExpired) as err:
        raise DataError(f"could not run lerobot with {python}: {err}") from err
    if proc.returncode != 0:
        tail = "\n".join(proc.stderr.strip().splitlines()[-5:])
        raise DataError(f"lerobot could not load {root}:\n{tail}")
    result: dict[str, Any] = json.loads(proc.stdout.strip().splitlines()[-1])
    return result
