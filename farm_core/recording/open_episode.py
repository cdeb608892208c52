"""One episode while it records: its MCAP writer and channels, the capture log of each stream, and the
threads, taps and workers that live as long as it does."""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import foxglove
from foxglove import Context
from foxglove.channel import Channel
from foxglove.channels import CompressedImageChannel, GridChannel, PoseInFrameChannel
from foxglove.mcap import MCAPCompression, MCAPWriteOptions

from farm_core.recording import channels as ch
from farm_core.recording.episode import EPISODE_MCAP, EpisodeLock, EpisodeMeta, StreamStats
from farm_core.recording.reader import METADATA_NAME
from farm_core.recording.recorder_config import DerivedStream, RecorderConfig
from farm_core.recording.sample_queues import QueueWorker, SampleTap
from farm_core.recording.stats import StatsConfig, compute_stream_stats

log = logging.getLogger(__name__)

#: the topic of each device kind's stream statistics
_DEVICE_TOPICS = {
    "camera": ch.TOPIC_CAMERA,
    "tactile": ch.TOPIC_TACTILE,
    "pose": ch.TOPIC_POSE,
    "gripper": ch.TOPIC_GRIPPER,
    "arm": ch.TOPIC_ARM_POSE,
}


class StreamLog:
    """Capture times and sequence numbers of one stream (for its statistics)."""

    def __init__(self, topic: str, nominal_rate_hz: float | None) -> None:
        self.topic = topic
        self.nominal_rate_hz = nominal_rate_hz
        self.t_ns: list[int] = []
        self.seq: list[int] = []
        self.overflow = 0
        self.lock = threading.Lock()
        self.last_wall = time.monotonic()

    def add(self, t_ns: int, seq: int | None) -> None:
        """Log a sample captured at ``t_ns`` (with its sequence number, when it has one)."""
        with self.lock:
            self.t_ns.append(t_ns)
            if seq is not None:
                self.seq.append(seq)
            self.last_wall = time.monotonic()

    def stats(self, cfg: StatsConfig) -> StreamStats:
        """The statistics of what was logged so far."""
        with self.lock:
            seq = self.seq if len(self.seq) == len(self.t_ns) else None
            return compute_stream_stats(self.topic, self.t_ns, seq, self.nominal_rate_hz, self.overflow, cfg)


class OpenEpisode:
    """Everything that lives for one episode: writer, channels, threads, stream logs."""

    def __init__(self, config: RecorderConfig, folder: Path, meta: EpisodeMeta, lock: EpisodeLock) -> None:
        self.cfg = config
        self.folder = folder
        self.meta = meta
        self.lock = lock
        self.error: str | None = None
        self.stopping = threading.Event()  # set when the episode ends or fails: flusher and sources stop
        self.draining = threading.Event()  # set when the episode ends: sources finish what is queued, then stop
        self.end_t_ns: int | None = None
        self.taps: dict[str, SampleTap] = {}
        self.write_lock = threading.Lock()
        self.ctx = Context()
        compression = {"zstd": MCAPCompression.Zstd, "lz4": MCAPCompression.Lz4, "none": None}[self.cfg.compression]
        self.writer = foxglove.open_mcap(
            folder / EPISODE_MCAP,
            context=self.ctx,
            writer_options=MCAPWriteOptions(
                compression=compression,
                chunk_size=self.cfg.chunk_size_bytes,
                profile="",
                compression_threads=0,
            ),
        )
        self.writer.write_metadata(
            METADATA_NAME,
            {
                "episode_id": meta.episode_id,
                "task": meta.task,
                "operator": meta.operator,
                "rig": meta.rig,
                "start_wall_ns": str(meta.start_wall_ns),
                "start_t_ns": str(meta.start_t_ns),
            },
        )
        self.logs: dict[str, StreamLog] = {}
        self.channels: dict[str, Any] = {}
        self.workers: dict[str, QueueWorker] = {}
        self.sources: list[threading.Thread] = []
        self.pump_counts: dict[str, int] = {}
        self.writer_closed = False

    # -- time --------------------------------------------------------------------------------------
    def log_time(self, t_ns: int) -> int:
        """The MCAP log time (wall ns) of capture time ``t_ns`` on the rig clock."""
        return max(0, self.meta.start_wall_ns + (t_ns - self.meta.start_t_ns))

    # -- channels ----------------------------------------------------------------------------------
    def image_channel(self, topic: str) -> Any:
        """The compressed-image channel of ``topic`` (made on first use)."""
        if topic not in self.channels:
            self.channels[topic] = CompressedImageChannel(topic, context=self.ctx)
        return self.channels[topic]

    def grid_channel(self, topic: str) -> Any:
        """The grid channel of ``topic`` (made on first use)."""
        if topic not in self.channels:
            self.channels[topic] = GridChannel(topic, context=self.ctx)
        return self.channels[topic]

    def pose_channel(self, topic: str) -> Any:
        """The pose-in-frame channel of ``topic`` (made on first use)."""
        if topic not in self.channels:
            self.channels[topic] = PoseInFrameChannel(topic, context=self.ctx)
        return self.channels[topic]

    def json_channel(self, topic: str) -> Channel:
        """The JSON channel of ``topic`` with its schema (made on first use)."""
        if topic not in self.channels:
            schema = ch.JSON_SCHEMAS.get(topic) or ch.values_schema()
            self.channels[topic] = Channel(topic, schema=schema, message_encoding="json", context=self.ctx)
        chan: Channel = self.channels[topic]
        return chan

    def open_streams(self, rates: Mapping[str, float | None], derived: Sequence[DerivedStream]) -> None:
        """The stream log of every device kind in ``rates`` (kind -> nominal rate) and of every derived stream,
        and their channels."""
        for kind, rate in rates.items():
            self.stream_log(kind, _DEVICE_TOPICS[kind], rate)
        for d in derived:
            topic = ch.TOPIC_FORCE if d.name == "force" else ch.TOPIC_WIDTH
            self.stream_log(d.name, topic, rates[d.source])
        # create every channel up front: workers never race to create one
        if "camera" in rates:
            self.image_channel(ch.TOPIC_CAMERA)
        if "tactile" in rates:
            self.image_channel(ch.TOPIC_TACTILE)
            if self.cfg.record_force_gt:
                self.grid_channel(ch.TOPIC_FORCE_GT)
        if "pose" in rates:
            self.pose_channel(ch.TOPIC_POSE)
            self.json_channel(ch.TOPIC_POSE_STATUS)
        if "gripper" in rates:
            self.json_channel(ch.TOPIC_GRIPPER)
        if "arm" in rates:
            self.pose_channel(ch.TOPIC_ARM_POSE)
            self.json_channel(ch.TOPIC_ARM_STATE)
        for d in derived:
            if d.name == "force":
                self.grid_channel(ch.TOPIC_FORCE)
                self.json_channel(ch.TOPIC_FORCE_TOTAL)
            else:
                self.json_channel(ch.TOPIC_WIDTH)

    def stream_log(self, name: str, topic: str, rate: float | None) -> StreamLog:
        """The log of stream ``name`` (made on first use)."""
        if name not in self.logs:
            self.logs[name] = StreamLog(topic, rate)
        return self.logs[name]

    def fail(self, message: str) -> None:
        """Stop the episode with ``message`` as its error (the first error is the one kept)."""
        if self.error is None:
            self.error = message
            log.error("recording of %s failed: %s", self.meta.episode_id, message)
        self.stopping.set()

    def finish(self, end_t_ns: int, drain_s: float, flusher: threading.Thread | None) -> None:
        """End the episode at ``end_t_ns`` (rig clock): the sources finish what is queued and stop, the workers
        get at most ``drain_s`` each (what they leave counts as overflow), then the flusher stops and the
        writer closes."""
        self.end_t_ns = end_t_ns
        for tap in self.taps.values():
            tap.remove()
        self.draining.set()
        for t in self.sources:
            t.join(self.cfg.join_timeout_s)
        self.stopping.set()
        for name, w in self.workers.items():
            left = w.finish(drain_s)
            if left:
                self.logs[name].overflow += left
                log.warning("%s: %d queued %s sample(s) were not written in time", self.meta.episode_id, left, name)
        if flusher is not None:
            flusher.join(self.cfg.join_timeout_s)
        if not self.writer_closed:
            self.writer_closed = True
            try:
                self.writer.close()
            except Exception as err:
                self.fail(
                    f"closing {self.folder / EPISODE_MCAP} failed ({err}): the disk may be full; "
                    "the episode is readable up to its last flush"
                )
