"""Read a raw episode back into numpy arrays per stream (``mcap`` stream reader + ``mcap-protobuf-support``).

The stream reader reads a file sequentially, so an episode cut short by a crash reads up to its last whole
record. A file that ends early although its ``episode.json`` says ``complete``, or one whose bytes are
damaged (bad magic, bad CRC, undecodable record), raises :class:`DataError`.
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt
from mcap.exceptions import EndOfFile, McapError, RecordLengthLimitExceeded
from mcap.records import Channel, DataEnd, Footer, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap_protobuf.decoder import DecoderFactory
from scipy.spatial.transform import Rotation

from farm_core.errors import DataError
from farm_core.recording import channels as ch
from farm_core.recording.episode import EPISODE_JSON, EPISODE_MCAP, EpisodeMeta, StreamStats, read_meta
from farm_core.recording.stats import StatsConfig, compute_stream_stats

#: MCAP metadata record written at the start of every episode (anchor of t_ns to log_time)
METADATA_NAME = "farm.episode"

#: length field of a chunk the writer had not finished (the placeholder it writes first)
UNFINISHED_CHUNK_LENGTH = 2**64 - 1

#: primary topic of each stream name (the streams counted in episode.json)
STREAM_TOPICS: dict[str, str] = {
    "camera": ch.TOPIC_CAMERA,
    "tactile": ch.TOPIC_TACTILE,
    "pose": ch.TOPIC_POSE,
    "gripper": ch.TOPIC_GRIPPER,
    "arm": ch.TOPIC_ARM_POSE,
    "force": ch.TOPIC_FORCE,
    "width": ch.TOPIC_WIDTH,
}


@dataclass
class StreamData:
    """One channel: capture times ``t_ns`` (rig clock, int64, sorted) and its fields.

    Images keep their JPEG bytes in ``blobs`` (decode with :meth:`image` / :meth:`images`); grids are
    ``fields["grid"]`` (N, 3, rows, cols) float32; poses ``position_m`` (N, 3), ``quaternion_xyzw`` (N, 4),
    ``rotation`` (N, 3, 3); JSON channels one array per key (numbers float64 with NaN for null, bools,
    lists as 2-D float arrays, strings as object arrays).
    """

    topic: str
    schema: str
    t_ns: npt.NDArray[np.int64]
    fields: dict[str, npt.NDArray[Any]] = field(default_factory=dict)
    blobs: list[bytes] | None = None

    def __len__(self) -> int:
        return int(self.t_ns.shape[0])

    def image(self, i: int) -> npt.NDArray[np.uint8]:
        """Frame ``i`` as HxWx3 uint8 RGB."""
        if self.blobs is None:
            raise DataError(f"{self.topic} is not an image channel")
        return ch.decode_jpeg(self.blobs[i])

    def images(
        self, indices: Iterable[int] | None = None, size: tuple[int, int] | None = None
    ) -> npt.NDArray[np.uint8]:
        """Frames (N, H, W, 3) uint8 RGB; ``size`` = (width, height) resizes each (INTER_AREA)."""
        idx = range(len(self)) if indices is None else indices
        frames = []
        for i in idx:
            img = self.image(int(i))
            if size is not None and (img.shape[1], img.shape[0]) != size:
                img = np.asarray(cv2.resize(img, size, interpolation=cv2.INTER_AREA), dtype=np.uint8)
            frames.append(img)
        if not frames:
            h, w = (size[1], size[0]) if size else (0, 0)
            return np.zeros((0, h, w, 3), np.uint8)
        return np.stack(frames)


@dataclass
class EpisodeData:
    """A read episode: ``streams`` by topic, its metadata, and whether the file ended cleanly."""

    path: Path
    meta: EpisodeMeta | None
    streams: dict[str, StreamData]
    truncated: bool
    anchor: dict[str, int]

    def stream(self, topic: str) -> StreamData:
        if topic not in self.streams or len(self.streams[topic]) == 0:
            have = ", ".join(sorted(t for t, s in self.streams.items() if len(s))) or "none"
            raise DataError(f"episode {self.path} has no '{topic}' stream (it has: {have})")
        return self.streams[topic]

    def has(self, topic: str) -> bool:
        return topic in self.streams and len(self.streams[topic]) > 0

    @property
    def task(self) -> str:
        return self.meta.task if self.meta else ""


def _resolve(path: str | Path) -> tuple[Path, EpisodeMeta | None]:
    p = Path(path)
    if p.is_dir():
        meta = read_meta(p)
        return p / meta.mcap, meta
    if p.is_file():
        file_meta = read_meta(p.parent) if (p.parent / EPISODE_JSON).is_file() else None
        return p, file_meta
    raise DataError(f"no episode at {p}: pass an episode folder or its {EPISODE_MCAP}")


@dataclass
class _Raw:
    schema: str
    encoding: str
    log_times: list[int] = field(default_factory=list)
    payloads: list[Any] = field(default_factory=list)


def _iter_raw(mcap_path: Path, topics: Sequence[str] | None) -> tuple[dict[str, _Raw], dict[str, int], bool]:
    """Messages per topic (decoded protobuf objects or raw JSON bytes), the anchor metadata, truncated?"""
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    raws: dict[int, _Raw] = {}
    decoders: dict[int, Any] = {}
    factory = DecoderFactory()
    anchor: dict[str, int] = {}
    truncated = True
    wanted = set(topics) if topics is not None else None
    try:
        with open(mcap_path, "rb") as f:
            for rec in StreamReader(f, skip_magic=False, emit_chunks=False, validate_crcs=True).records:
                if isinstance(rec, Message):
                    chan = channels.get(rec.channel_id)
                    if chan is None or rec.channel_id not in raws:
                        continue
                    raw = raws[rec.channel_id]
                    dec = decoders.get(rec.channel_id)
                    raw.log_times.append(rec.log_time)
                    raw.payloads.append(dec(rec.data) if dec else rec.data)
                elif isinstance(rec, Schema):
                    schemas[rec.id] = rec
                elif isinstance(rec, Channel):
                    channels[rec.id] = rec
                    if (wanted is None or rec.topic in wanted) and rec.id not in raws:
                        sch = schemas.get(rec.schema_id)
                        raws[rec.id] = _Raw(sch.name if sch else "", rec.message_encoding)
                        dec = factory.decoder_for(rec.message_encoding, sch)
                        if dec is not None:
                            decoders[rec.id] = dec
                elif isinstance(rec, Metadata) and rec.name == METADATA_NAME:
                    anchor = {k: int(v) for k, v in rec.metadata.items() if v.lstrip("-").isdigit()}
                elif isinstance(rec, DataEnd | Footer):
                    truncated = False
    except EndOfFile:
        truncated = True
    except RecordLengthLimitExceeded as err:
        # the writer opens a chunk with a placeholder length (all ones) and fills it in when the chunk is
        # finished: a file cut inside an unfinished chunk ends there, everything before it is whole
        if str(UNFINISHED_CHUNK_LENGTH) not in str(err):
            raise DataError(f"{mcap_path} is corrupted ({err}): it cannot be read") from err
        truncated = True
    except Exception as err:
        # a file cut by a crash may end inside a record's fields; it then lacks the closing magic, and what
        # was read before the cut is whole. A file that has its closing magic but fails is damaged.
        if not _ends_with_magic(mcap_path):
            truncated = True
        elif isinstance(err, McapError | ValueError | OSError):
            raise DataError(
                f"{mcap_path} is corrupted ({type(err).__name__}: {err}): it cannot be read; restore it from a "
                "backup or leave it out of the dataset"
            ) from err
        else:  # protobuf DecodeError and friends from a damaged record
            raise DataError(
                f"{mcap_path} has an undecodable record ({type(err).__name__}: {err}): it is corrupted"
            ) from err
    by_topic: dict[str, _Raw] = {}
    for cid, raw in raws.items():
        by_topic[channels[cid].topic] = raw
    return by_topic, anchor, truncated


def _json_fields(payloads: list[bytes]) -> dict[str, npt.NDArray[Any]]:
    rows = [json.loads(p) for p in payloads]
    keys: list[str] = []
    for r in rows:
        for k in r:
            if k not in keys:
                keys.append(k)
    out: dict[str, npt.NDArray[Any]] = {}
    for k in keys:
        vals = [r.get(k) for r in rows]
        sample = next((v for v in vals if v is not None), None)
        if isinstance(sample, bool):
            out[k] = np.array([bool(v) for v in vals], dtype=bool)
        elif isinstance(sample, int | float) or sample is None:
            out[k] = np.array([np.nan if v is None else float(v) for v in vals], dtype=np.float64)
        elif isinstance(sample, list):
            n = len(sample)
            out[k] = np.array(
                [[np.nan if x is None else float(x) for x in v] if v is not None else [np.nan] * n for v in vals],
                dtype=np.float64,
            )
        else:
            out[k] = np.array(vals, dtype=object)
    return out


def _to_stream(topic: str, raw: _Raw, to_t_ns: Any) -> StreamData:
    lt = np.asarray(raw.log_times, dtype=np.int64)
    order = np.argsort(lt, kind="stable")
    t_ns = to_t_ns(lt[order])
    payloads = [raw.payloads[i] for i in order]
    s = StreamData(topic=topic, schema=raw.schema, t_ns=t_ns)
    if raw.schema == "foxglove.CompressedImage":
        s.blobs = [bytes(p.data) for p in payloads]
    elif raw.schema == "foxglove.Grid":
        grids = [ch.grid_from_message(p.column_count, p.row_stride, p.data) for p in payloads]
        s.fields["grid"] = np.stack(grids) if grids else np.zeros((0, 3, 24, 32), np.float32)
    elif raw.schema == "foxglove.PoseInFrame":
        pos = np.array([[p.pose.position.x, p.pose.position.y, p.pose.position.z] for p in payloads], dtype=np.float64)
        quat = np.array(
            [
                [p.pose.orientation.x, p.pose.orientation.y, p.pose.orientation.z, p.pose.orientation.w]
                for p in payloads
            ],
            dtype=np.float64,
        )
        s.fields["position_m"] = pos.reshape(-1, 3)
        s.fields["quaternion_xyzw"] = quat.reshape(-1, 4)
        s.fields["rotation"] = Rotation.from_quat(quat).as_matrix() if len(quat) else np.zeros((0, 3, 3))
    elif raw.encoding == "json":
        s.fields = _json_fields(payloads)
    else:
        s.blobs = [bytes(p) if isinstance(p, bytes | bytearray) else p.SerializeToString() for p in payloads]
    return s


#: the bytes every complete MCAP file starts and ends with
MCAP_MAGIC = b"\x89MCAP0\r\n"


def _ends_with_magic(path: Path) -> bool:
    with path.open("rb") as f:
        f.seek(0, 2)
        if f.tell() < len(MCAP_MAGIC):
            return False
        f.seek(-len(MCAP_MAGIC), 2)
        return f.read() == MCAP_MAGIC


def read_episode(path: str | Path, topics: Sequence[str] | None = None) -> EpisodeData:
    """Read an episode folder (or an MCAP file) into :class:`EpisodeData`.

    ``topics`` limits decoding to those channels. Capture times are recovered exactly from ``log_time``
    through the episode's anchor (``start_wall_ns``, ``start_t_ns``). Raises :class:`DataError` for a damaged
    file, and for a truncated one whose metadata says it was saved complete.
    """
    mcap_path, meta = _resolve(path)
    if not mcap_path.is_file():
        raise DataError(f"{mcap_path} is missing: the episode has no recording")
    raws, anchor, truncated = _iter_raw(mcap_path, topics)
    if meta is not None:
        anchor = {"start_wall_ns": meta.start_wall_ns, "start_t_ns": meta.start_t_ns}
    if truncated and meta is not None and meta.status == "complete":
        raise DataError(
            f"{mcap_path} ends early although {EPISODE_JSON} says the episode is complete: the file was damaged"
            " after saving; restore it or leave the episode out"
        )
    wall0 = int(anchor.get("start_wall_ns", 0))
    mono0 = int(anchor.get("start_t_ns", 0))

    def to_t_ns(lt: npt.NDArray[np.int64]) -> npt.NDArray[np.int64]:
        return (lt - wall0 + mono0).astype(np.int64)

    streams = {topic: _to_stream(topic, raw, to_t_ns) for topic, raw in raws.items()}
    return EpisodeData(path=mcap_path.parent, meta=meta, streams=streams, truncated=truncated, anchor=anchor)


def stream_stats_from_file(mcap_path: Path, meta: EpisodeMeta) -> tuple[dict[str, StreamStats], float]:
    """Statistics of the readable part of an episode file (used to describe interrupted episodes)."""
    raws, _, _ = _iter_raw(mcap_path, None)
    out: dict[str, StreamStats] = {}
    last = meta.start_wall_ns
    topic_to_name = {v: k for k, v in STREAM_TOPICS.items()}
    for topic, raw in raws.items():
        name = topic_to_name.get(topic)
        if name is None and topic.startswith(ch.TARGET_PREFIX):
            name = "targets/" + topic[len(ch.TARGET_PREFIX) :]
        if name is None:
            continue
        lt = np.asarray(raw.log_times, dtype=np.int64)
        t = lt - meta.start_wall_ns + meta.start_t_ns
        seq = None
        prev = meta.streams.get(name)
        out[name] = compute_stream_stats(topic, t, seq, prev.nominal_rate_hz if prev else None, 0, StatsConfig())
        if lt.size:
            last = max(last, int(lt.max()))
    return out, (last - meta.start_wall_ns) / 1e9
