"""The multi-stream recorder: every stream of a :class:`~farm_core.rig.Rig` at its native rate into one MCAP
file per episode (foxglove-sdk writer), plus ``episode.json``.

Life cycle::

    rec = Recorder(rig, "data/episodes", RecorderConfig())
    rec.start(task="plant", operator="alice")    # folder, episode.json (status "recording"), threads
    ...                                          # samples flow; rec.log_values("expert", t_ns, {...})
    meta = rec.save()                            # or rec.discard()
    rec.stop()                                   # stops the recorder (saves an open episode first)

Threads: one source thread per device takes every sample the device publishes (a tap on the device's
publish path queues each one; ``source="read"`` uses ``Device.read`` instead) and hands it on at once;
JPEG encoding and derived streams (FEATS force from tactile frames, ArUco width from camera frames) run in
their own worker threads, so :meth:`save` only drains short queues and closes the file. With
``mode="pump"`` no source threads run and the caller calls :meth:`pump` after each step of a synchronously
stepped simulation instead.

Crash safety: the MCAP writer is chunked and flushed every ``flush_interval_s``; after ``kill -9`` the file
is readable up to its last flush by the stream reader, and :func:`~farm_core.recording.episode.scan_episodes`
marks the episode ``incomplete``. An I/O error (disk full) stops the episode, which is then saved as
``failed`` with the error; other episodes are never touched.
"""

from __future__ import annotations

import contextlib
import logging
import queue
import shutil
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import foxglove
import numpy as np
import numpy.typing as npt
from foxglove import Context
from foxglove.channel import Channel
from foxglove.channels import CompressedImageChannel, GridChannel, PoseInFrameChannel
from foxglove.mcap import MCAPCompression, MCAPWriteOptions

from farm_core.devices.base import Device
from farm_core.devices.samples import ArmState, CameraFrame, GripperState, PoseSample, TactileFrame
from farm_core.errors import ConfigurationError, DataError, DeviceError, StaleSampleError
from farm_core.recording import channels as ch
from farm_core.recording.episode import (
    EPISODE_MCAP,
    EpisodeLock,
    EpisodeMeta,
    StreamStats,
    next_episode_id,
    write_meta,
)
from farm_core.recording.reader import METADATA_NAME
from farm_core.recording.sink_warnings import limit_sink_warnings
from farm_core.recording.stats import StatsConfig, compute_stream_stats

log = logging.getLogger(__name__)

STREAM_KINDS = ("camera", "tactile", "pose", "gripper", "arm")

#: a derived stream: ``fn(sample)`` runs in a worker thread on every sample of device ``source``.
#: kind "force": fn(TactileFrame) -> (3, 24, 32) grid in N (FEATS sign), or None to skip the frame;
#: kind "width": fn(CameraFrame) -> width in m, or None when the markers are not seen.
DerivedKind = Literal["force", "width"]


@dataclass
class DerivedStream:
    """``fn(sample) -> value``; ``batch_fn(samples) -> values`` (optional) computes several queued samples in
    one call (one network forward pass), up to ``max_batch``, when the stream falls behind."""

    name: DerivedKind
    source: Literal["camera", "tactile"]
    fn: Callable[[Any], Any]
    batch_fn: Callable[[list[Any]], list[Any]] | None = None
    max_batch: int = 8
    #: what computes it (JSON-ready), kept in the episode's ``derived`` metadata so that a later
    #: re-computation can tell whether it would use the same estimator
    provenance: Mapping[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class RecorderConfig:
    """Recorder parameters.

    ``flush_interval_s``: period of MCAP flushes (the most data a crash can lose); ``chunk_size_bytes``:
    MCAP chunk target; ``queue_max``: samples an encoder may lag behind before samples are dropped (and
    counted as ``overflow``); ``read_timeout_s``: how long a source thread waits per read;
    ``first_sample_timeout_s``: how long :meth:`Recorder.start` waits for every required stream's first
    sample; ``stall_timeout_s``: a required stream silent this long fails the episode;
    ``required``: device kinds that must be present and streaming (others are recorded when present);
    ``pump_waits_for_encoders``: in pump mode a full encoder queue blocks the caller instead of dropping,
    and :meth:`Recorder.save` waits up to ``pump_drain_timeout_s`` for the queues to drain (in thread mode
    ``join_timeout_s``; what is left is counted as ``overflow``); ``derived_queue_max``: queue of a derived
    stream (small, so that a slow estimator throttles a pumped simulation instead of piling up work);
    ``source`` (thread mode): ``"tap"`` queues every published sample (lossless, see :class:`_Tap`),
    ``"read"`` uses ``Device.read`` (newest sample only; may miss one of two back-to-back samples).
    """

    jpeg_quality_camera: int = 90
    jpeg_quality_tactile: int = 95
    flush_interval_s: float = 0.5
    chunk_size_bytes: int = 1 << 20
    compression: Literal["zstd", "lz4", "none"] = "zstd"
    queue_max: int = 256
    read_timeout_s: float = 0.1
    first_sample_timeout_s: float = 5.0
    stall_timeout_s: float = 2.0
    required: tuple[str, ...] = ()
    record_arm: bool = True
    record_force_gt: bool = True
    join_timeout_s: float = 2.0
    pump_waits_for_encoders: bool = True
    pump_drain_timeout_s: float = 120.0
    derived_queue_max: int = 16
    source: Literal["tap", "read"] = "tap"
    stats: StatsConfig = field(default_factory=StatsConfig)

    def __post_init__(self) -> None:
        for kind in self.required:
            if kind not in STREAM_KINDS:
                raise ConfigurationError(f"RecorderConfig.required: unknown stream '{kind}' ({STREAM_KINDS})")
        if self.flush_interval_s <= 0:
            raise ConfigurationError("RecorderConfig.flush_interval_s must be > 0")


class _StreamLog:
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
        with self.lock:
            self.t_ns.append(t_ns)
            if seq is not None:
                self.seq.append(seq)
            self.last_wall = time.monotonic()

    def stats(self, cfg: StatsConfig) -> StreamStats:
        with self.lock:
            seq = self.seq if len(self.seq) == len(self.t_ns) else None
            return compute_stream_stats(self.topic, self.t_ns, seq, self.nominal_rate_hz, self.overflow, cfg)


class _Worker:
    """A thread consuming one queue until :meth:`finish`: ``fn(item)`` per item, or ``batch_fn(items)`` on
    everything queued (up to ``max_batch``) when given."""

    def __init__(
        self,
        name: str,
        fn: Callable[[Any], None],
        maxsize: int,
        on_error: Callable[[str], None],
        batch_fn: Callable[[list[Any]], None] | None = None,
        max_batch: int = 1,
    ):
        self.name = name
        self.fn = fn
        self.batch_fn = batch_fn
        self.max_batch = max(1, max_batch)
        self.q: queue.Queue[Any] = queue.Queue(maxsize=maxsize)
        self.on_error = on_error
        self.closing = threading.Event()
        self.discard = threading.Event()
        self.thread = threading.Thread(target=self._run, name=f"rec-{name}", daemon=True)
        self.thread.start()

    def _run(self) -> None:
        while True:
            try:
                items = [self.q.get(timeout=0.05)]
            except queue.Empty:
                if self.closing.is_set():
                    return
                continue
            if self.batch_fn is not None:
                while len(items) < self.max_batch:
                    try:
                        items.append(self.q.get_nowait())
                    except queue.Empty:
                        break
            try:
                if not self.discard.is_set():
                    if self.batch_fn is not None:
                        self.batch_fn(items)
                    else:
                        self.fn(items[0])
            except Exception as err:
                self.on_error(f"{self.name}: {type(err).__name__}: {err}")
            finally:
                for _ in items:
                    self.q.task_done()

    def offer(self, item: Any) -> bool:
        try:
            self.q.put_nowait(item)
            return True
        except queue.Full:
            return False

    def finish(self, timeout_s: float) -> int:
        """Process what is queued, waiting at most ``timeout_s``; returns how many items were left undone."""
        self.closing.set()
        self.thread.join(timeout_s)
        if not self.thread.is_alive():
            return 0
        self.discard.set()
        return self.q.qsize() + 1  # the queue and (about) the batch in progress


class _Tap:
    """Receives every sample a device publishes, in order, through :meth:`Device.subscribe`.

    ``Device.read`` returns only the newest sample, so a reader that wakes after two quick publishes (the
    simulation publishes in 10 ms bursts; a driver may deliver a backlog) loses one. The tap queues each
    sample on the publishing thread at the cost of one queue put, and is removed when the episode ends.
    """

    def __init__(self, dev: Device[Any]) -> None:
        self.dev = dev
        self.q: queue.SimpleQueue[Any] = queue.SimpleQueue()
        self._unsubscribe = dev.subscribe(self.q.put)

    def remove(self) -> None:
        self._unsubscribe()


def _single(batch: Callable[[list[Any]], None]) -> Callable[[Any], None]:
    def one(item: Any) -> None:
        batch([item])

    return one


def _nominal_rate(dev: Device[Any]) -> float | None:
    rate = getattr(dev, "rate_hz", None)
    try:
        return float(rate) if rate else None
    except (TypeError, ValueError):
        return None


class _Episode:
    """Everything that lives for one episode: writer, channels, threads, stream logs."""

    def __init__(self, rec: Recorder, folder: Path, meta: EpisodeMeta, lock: EpisodeLock) -> None:
        self.rec = rec
        self.cfg = rec.config
        self.folder = folder
        self.meta = meta
        self.lock = lock
        self.error: str | None = None
        self.stopping = threading.Event()  # set when the episode ends or fails: flusher and sources stop
        self.draining = threading.Event()  # set when the episode ends: sources finish what is queued, then stop
        self.end_t_ns: int | None = None
        self.taps: dict[str, _Tap] = {}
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
        self.logs: dict[str, _StreamLog] = {}
        self.channels: dict[str, Any] = {}
        self.workers: dict[str, _Worker] = {}
        self.sources: list[threading.Thread] = []
        self.pump_counts: dict[str, int] = {}
        self.writer_closed = False

    # -- time --------------------------------------------------------------------------------------
    def log_time(self, t_ns: int) -> int:
        return max(0, self.meta.start_wall_ns + (t_ns - self.meta.start_t_ns))

    # -- channels ----------------------------------------------------------------------------------
    def image_channel(self, topic: str) -> Any:
        if topic not in self.channels:
            self.channels[topic] = CompressedImageChannel(topic, context=self.ctx)
        return self.channels[topic]

    def grid_channel(self, topic: str) -> Any:
        if topic not in self.channels:
            self.channels[topic] = GridChannel(topic, context=self.ctx)
        return self.channels[topic]

    def pose_channel(self, topic: str) -> Any:
        if topic not in self.channels:
            self.channels[topic] = PoseInFrameChannel(topic, context=self.ctx)
        return self.channels[topic]

    def json_channel(self, topic: str) -> Channel:
        if topic not in self.channels:
            schema = ch.JSON_SCHEMAS.get(topic) or ch.values_schema()
            self.channels[topic] = Channel(topic, schema=schema, message_encoding="json", context=self.ctx)
        chan: Channel = self.channels[topic]
        return chan

    def stream_log(self, name: str, topic: str, rate: float | None) -> _StreamLog:
        if name not in self.logs:
            self.logs[name] = _StreamLog(topic, rate)
        return self.logs[name]

    def fail(self, message: str) -> None:
        if self.error is None:
            self.error = message
            log.error("recording of %s failed: %s", self.meta.episode_id, message)
        self.stopping.set()


class Recorder:
    """Records a rig's streams into episode folders under ``root`` (see the module docstring)."""

    def __init__(
        self,
        rig: Any,
        root: str | Path,
        config: RecorderConfig | None = None,
        derived: list[DerivedStream] | None = None,
        mode: Literal["thread", "pump"] = "thread",
    ) -> None:
        limit_sink_warnings()  # a full disk: one warning from the SDK, not one per message after it
        self.rig = rig
        self.root = Path(root)
        self.config = config or RecorderConfig()
        self.derived = list(derived or [])
        self.mode = mode
        self._ep: _Episode | None = None
        self._flusher: threading.Thread | None = None
        self._stopped = False
        devices = self.devices()
        missing = [k for k in self.config.required if k not in devices]
        if missing:
            raise ConfigurationError(
                f"rig '{getattr(rig, 'name', '?')}' lacks required stream(s) {', '.join(missing)}: "
                "add the device to the rig file or drop it from RecorderConfig.required"
            )
        for d in self.derived:
            if d.source not in devices:
                raise ConfigurationError(f"derived stream '{d.name}' needs the rig's {d.source}, which is absent")

    def devices(self) -> dict[str, Device[Any]]:
        devs: dict[str, Device[Any]] = dict(self.rig.devices())
        if not self.config.record_arm:
            devs.pop("arm", None)
        return devs

    @property
    def recording(self) -> bool:
        return self._ep is not None

    @property
    def error(self) -> str | None:
        """The error that stopped the current episode, if any (disk full, stalled stream, encoder error)."""
        return self._ep.error if self._ep else None

    def live_stats(self) -> dict[str, StreamStats]:
        """Statistics of the episode being recorded so far, per stream (empty when none is recording)."""
        ep = self._ep
        if ep is None:
            return {}
        return {k: lg.stats(self.config.stats) for k, lg in list(ep.logs.items())}

    @property
    def episode_folder(self) -> Path | None:
        return self._ep.folder if self._ep else None

    # -- start -------------------------------------------------------------------------------------
    def start(
        self,
        task: str,
        operator: str = "unknown",
        notes: Mapping[str, Any] | None = None,
        episode_id: str | None = None,
    ) -> EpisodeMeta:
        """Open a new episode folder and start recording every stream; returns the initial metadata."""
        if self._stopped:
            raise DataError("recorder was stopped: create a new Recorder")
        if self._ep is not None:
            raise DataError(f"episode {self._ep.meta.episode_id} is still recording: save() or discard() it first")
        self.root.mkdir(parents=True, exist_ok=True)
        eid = episode_id or next_episode_id(self.root)
        folder = self.root / eid
        try:
            folder.mkdir()
        except FileExistsError as err:
            raise DataError(f"episode folder {folder} already exists: choose another episode id") from err
        lock = EpisodeLock(folder)
        if not lock.acquire():
            raise DataError(f"{folder} is being recorded by another process")
        clock = getattr(self.rig, "clock", None)
        start_t_ns = clock.now_ns() if clock is not None else time.monotonic_ns()
        meta = EpisodeMeta(
            episode_id=eid,
            task=task,
            operator=operator,
            rig=str(getattr(self.rig, "name", "?")),
            start_wall_ns=time.time_ns(),
            start_t_ns=start_t_ns,
            notes=dict(notes or {}),
            derived={d.name: dict(d.provenance) for d in self.derived},
        )
        try:
            write_meta(folder, meta)
            ep = _Episode(self, folder, meta, lock)
        except BaseException:
            lock.release()
            shutil.rmtree(folder, ignore_errors=True)
            raise
        self._ep = ep
        try:
            self._start_threads(ep)
            self._wait_first_samples(ep)
        except BaseException:
            self.discard()
            raise
        return meta

    def _start_threads(self, ep: _Episode) -> None:
        devices = self.devices()
        for kind in ("camera", "tactile"):
            if kind in devices:
                ep.workers[kind] = _Worker(kind, self._encode_image_item(ep, kind), self.config.queue_max, ep.fail)
        for d in self.derived:
            run = self._derived_item(ep, d)
            ep.workers[d.name] = _Worker(
                d.name,
                _single(run),
                self.config.derived_queue_max,
                ep.fail,
                batch_fn=run,
                max_batch=d.max_batch if d.batch_fn is not None else 1,
            )
        for kind, dev in devices.items():
            topic = {
                "camera": ch.TOPIC_CAMERA,
                "tactile": ch.TOPIC_TACTILE,
                "pose": ch.TOPIC_POSE,
                "gripper": ch.TOPIC_GRIPPER,
                "arm": ch.TOPIC_ARM_POSE,
            }[kind]
            ep.stream_log(kind, topic, _nominal_rate(dev))
            ep.pump_counts[kind] = dev.sample_count
        for d in self.derived:
            src_rate = _nominal_rate(devices[d.source])
            topic = ch.TOPIC_FORCE if d.name == "force" else ch.TOPIC_WIDTH
            ep.stream_log(d.name, topic, src_rate)
        # create every channel up front: workers never race to create one
        if "camera" in devices:
            ep.image_channel(ch.TOPIC_CAMERA)
        if "tactile" in devices:
            ep.image_channel(ch.TOPIC_TACTILE)
            if self.config.record_force_gt:
                ep.grid_channel(ch.TOPIC_FORCE_GT)
        if "pose" in devices:
            ep.pose_channel(ch.TOPIC_POSE)
            ep.json_channel(ch.TOPIC_POSE_STATUS)
        if "gripper" in devices:
            ep.json_channel(ch.TOPIC_GRIPPER)
        if "arm" in devices:
            ep.pose_channel(ch.TOPIC_ARM_POSE)
            ep.json_channel(ch.TOPIC_ARM_STATE)
        for d in self.derived:
            if d.name == "force":
                ep.grid_channel(ch.TOPIC_FORCE)
                ep.json_channel(ch.TOPIC_FORCE_TOTAL)
            else:
                ep.json_channel(ch.TOPIC_WIDTH)
        if self.mode == "thread":
            for kind, dev in devices.items():
                if self.config.source == "tap":
                    ep.taps[kind] = _Tap(dev)
                t = threading.Thread(
                    target=self._source_loop, args=(ep, kind, dev), name=f"rec-src-{kind}", daemon=True
                )
                ep.sources.append(t)
                t.start()
        ep.meta.streams = {k: lg.stats(self.config.stats) for k, lg in ep.logs.items()}
        write_meta(ep.folder, ep.meta)
        self._flusher = threading.Thread(target=self._flush_loop, args=(ep,), name="rec-flush", daemon=True)
        self._flusher.start()

    def _wait_first_samples(self, ep: _Episode) -> None:
        if not self.config.required:
            return
        deadline = time.monotonic() + self.config.first_sample_timeout_s
        while True:
            waiting = [k for k in self.config.required if not ep.logs[k].t_ns]
            if not waiting:
                return
            if ep.error:
                raise DataError(ep.error)
            if time.monotonic() > deadline:
                raise DeviceError(
                    f"stream(s) {', '.join(waiting)} delivered no sample within "
                    f"{self.config.first_sample_timeout_s:.1f} s of the start: check that the device is "
                    "connected and streaming (for the simulation: that the world is running)"
                )
            if self.mode == "pump":
                return  # the caller steps the world; stalls are caught by save()
            time.sleep(0.005)

    # -- sample flow -------------------------------------------------------------------------------
    def _source_loop(self, ep: _Episode, kind: str, dev: Device[Any]) -> None:
        tap = ep.taps.get(kind)
        while not ep.stopping.is_set():
            try:
                if tap is not None:
                    try:
                        sample = tap.q.get(timeout=self.config.read_timeout_s)
                    except queue.Empty:
                        if ep.draining.is_set():
                            return
                        self._check_stall(ep, kind)
                        continue
                else:
                    if ep.draining.is_set():
                        return
                    sample = dev.read(timeout_s=self.config.read_timeout_s)
            except StaleSampleError:
                continue
            except DeviceError:
                self._check_stall(ep, kind)
                continue
            except Exception as err:
                ep.fail(f"stream '{kind}': {type(err).__name__}: {err}")
                return
            self._dispatch(ep, kind, sample)

    def _check_stall(self, ep: _Episode, kind: str) -> None:
        if kind in self.config.required and time.monotonic() - ep.logs[kind].last_wall > self.config.stall_timeout_s:
            ep.fail(f"stream '{kind}' delivered no sample for {self.config.stall_timeout_s:.1f} s")

    def pump(self) -> int:
        """``mode="pump"``: take every device's newest sample if it is new; returns how many were taken.

        Call it after every step of a synchronously stepped world (at least once per fastest device period).
        """
        ep = self._ep
        if ep is None or ep.stopping.is_set():
            return 0
        taken = 0
        for kind, dev in self.devices().items():
            count = dev.sample_count
            if count <= ep.pump_counts.get(kind, 0):
                continue
            ep.pump_counts[kind] = count
            try:
                sample = dev.read_latest(max_age_s=1e9)
            except DeviceError:
                continue
            self._dispatch(ep, kind, sample)
            taken += 1
        return taken

    def _dispatch(self, ep: _Episode, kind: str, sample: Any) -> None:
        if sample.t_ns < ep.meta.start_t_ns or (ep.end_t_ns is not None and sample.t_ns > ep.end_t_ns):
            return  # captured before the episode started (a buffered sample) or after it ended
        if ep.error is not None:
            return
        slog = ep.logs[kind]
        seq = getattr(sample, "seq", None)
        slog.add(int(sample.t_ns), int(seq) if seq else None)
        if kind in ("camera", "tactile"):
            if not self._hand_on(ep.workers[kind], sample):
                slog.overflow += 1
            for d in self.derived:
                if d.source == kind and not self._hand_on(ep.workers[d.name], sample):
                    ep.logs[d.name].overflow += 1
            if kind == "tactile" and self.config.record_force_gt and sample.grid_gt_n is not None:
                self._write(
                    ep,
                    lambda: ep.grid_channel(ch.TOPIC_FORCE_GT).log(
                        ch.force_grid(ep.log_time(sample.t_ns), sample.grid_gt_n), log_time=ep.log_time(sample.t_ns)
                    ),
                )
        elif kind == "pose":
            self._write_pose(ep, sample)
        elif kind == "gripper":
            self._write_gripper(ep, sample)
        elif kind == "arm":
            self._write_arm(ep, sample)

    def _hand_on(self, worker: _Worker, sample: Any) -> bool:
        """Queue ``sample`` for a worker. In pump mode a full queue makes the stepping thread wait (the
        simulation slows down, nothing is lost); in thread mode the sample is dropped and counted."""
        if self.mode == "pump" and self.config.pump_waits_for_encoders:
            worker.q.put(sample)
            return True
        return worker.offer(sample)

    def _write(self, ep: _Episode, fn: Callable[[], None]) -> None:
        try:
            fn()
        except Exception as err:
            ep.fail(f"writing {ep.folder / EPISODE_MCAP}: {type(err).__name__}: {err}")

    def _encode_image_item(self, ep: _Episode, kind: str) -> Callable[[Any], None]:
        quality = self.config.jpeg_quality_camera if kind == "camera" else self.config.jpeg_quality_tactile
        topic = ch.TOPIC_CAMERA if kind == "camera" else ch.TOPIC_TACTILE
        frame_id = ch.FRAME_CAMERA if kind == "camera" else ch.FRAME_TACTILE
        chan = ep.image_channel(topic)

        def encode(sample: CameraFrame | TactileFrame) -> None:
            if sample.image is None:
                return
            jpeg = ch.encode_jpeg(sample.image, quality)
            lt = ep.log_time(sample.t_ns)
            chan.log(ch.compressed_image(lt, frame_id, jpeg), log_time=lt)

        return encode

    def _derived_item(self, ep: _Episode, d: DerivedStream) -> Callable[[list[Any]], None]:
        def write(sample: Any, value: Any) -> None:
            lt = ep.log_time(sample.t_ns)
            if d.name == "force":
                if value is None:
                    return
                grid = np.asarray(value, dtype=np.float32)
                ep.grid_channel(ch.TOPIC_FORCE).log(ch.force_grid(lt, grid), log_time=lt)
                tot = grid.reshape(3, -1).sum(axis=1)
                ep.json_channel(ch.TOPIC_FORCE_TOTAL).log(
                    ch.json_bytes({"fx_n": float(tot[0]), "fy_n": float(tot[1]), "fz_n": float(tot[2])}), log_time=lt
                )
            else:
                width = None if value is None else float(value)
                ep.json_channel(ch.TOPIC_WIDTH).log(
                    ch.json_bytes(
                        {"width_m": width if width is not None else float("nan"), "detected": width is not None}
                    ),
                    log_time=lt,
                )
            ep.logs[d.name].add(int(sample.t_ns), None)

        def run(samples: list[Any]) -> None:
            if d.batch_fn is not None and len(samples) > 1:
                values = d.batch_fn(samples)
                if len(values) != len(samples):
                    raise DataError(f"derived stream {d.name}: batch gave {len(values)} values for {len(samples)}")
            else:
                values = [d.fn(x) for x in samples]
            for sample, value in zip(samples, values, strict=True):
                write(sample, value)

        return run

    def _write_pose(self, ep: _Episode, s: PoseSample) -> None:
        lt = ep.log_time(s.t_ns)

        def w() -> None:
            ep.pose_channel(ch.TOPIC_POSE).log(
                ch.pose_in_frame(lt, ch.FRAME_TRACKER, s.position_m, s.rotation), log_time=lt
            )
            ep.json_channel(ch.TOPIC_POSE_STATUS).log(
                ch.json_bytes({"tracked": bool(s.tracked), "seq": int(s.seq)}), log_time=lt
            )

        self._write(ep, w)

    def _write_gripper(self, ep: _Episode, s: GripperState) -> None:
        lt = ep.log_time(s.t_ns)
        payload = {
            "present_position_ticks": int(s.present_position_ticks),
            "goal_position_ticks": int(s.goal_position_ticks),
            "present_load": float(s.present_load),
            "width_m": float(s.width_m),
            "torque_enabled": bool(s.torque_enabled),
            "seq": int(s.seq),
        }
        self._write(ep, lambda: ep.json_channel(ch.TOPIC_GRIPPER).log(ch.json_bytes(payload), log_time=lt))

    def _write_arm(self, ep: _Episode, s: ArmState) -> None:
        lt = ep.log_time(s.t_ns)
        T = np.asarray(s.T_base_ee, dtype=np.float64)

        def w() -> None:
            ep.pose_channel(ch.TOPIC_ARM_POSE).log(
                ch.pose_in_frame(lt, ch.FRAME_BASE, T[:3, 3], T[:3, :3]), log_time=lt
            )
            ep.json_channel(ch.TOPIC_ARM_STATE).log(
                ch.json_bytes({"wrench_ee": np.asarray(s.wrench_ee, dtype=float).tolist(), "error": s.error}),
                log_time=lt,
            )

        self._write(ep, w)

    def log_values(self, name: str, t_ns: int, values: Mapping[str, float | str | npt.ArrayLike]) -> None:
        """Record an application stream (e.g. the expert's targets) on ``/targets/<name>`` at capture time t_ns.

        Values are numbers, strings, or arrays of numbers; every call should use the same keys.
        """
        ep = self._ep
        if ep is None:
            raise DataError("no episode is recording: call start() first")
        if ep.stopping.is_set():
            return
        if not name or "/" in name:
            raise ConfigurationError(f"target stream name '{name}' must be non-empty and contain no '/'")
        topic = ch.TARGET_PREFIX + name
        key = f"targets/{name}"
        slog = ep.stream_log(key, topic, None)
        payload = {k: (np.asarray(v, dtype=float).tolist() if not isinstance(v, str) else v) for k, v in values.items()}
        lt = ep.log_time(int(t_ns))
        with ep.write_lock:
            self._write(ep, lambda: ep.json_channel(topic).log(ch.json_bytes(payload), log_time=lt))
        slog.add(int(t_ns), None)

    # -- flushing ----------------------------------------------------------------------------------
    def flush(self) -> None:
        """Encode every queued sample and flush the MCAP file now (a crash after this loses nothing before it).

        Raises :class:`DataError` when the episode already failed or the flush fails (disk full).
        """
        ep = self._require_episode()
        if self.mode == "pump":
            self.pump()
        for w in ep.workers.values():
            w.q.join()
        try:
            with ep.write_lock:
                ep.writer.flush()
        except Exception as err:
            ep.fail(f"writing {ep.folder / EPISODE_MCAP} failed ({err}): the disk may be full")
        if ep.error:
            raise DataError(ep.error)

    def _flush_loop(self, ep: _Episode) -> None:
        while not ep.stopping.wait(self.config.flush_interval_s):
            try:
                ep.writer.flush()
            except Exception as err:
                ep.fail(
                    f"writing {ep.folder / EPISODE_MCAP} failed ({err}): the disk may be full; "
                    "the episode is readable up to its last flush"
                )
                return
            if self.config.required and self.mode == "thread":
                now = time.monotonic()
                for k in self.config.required:
                    if now - ep.logs[k].last_wall > self.config.stall_timeout_s:
                        ep.fail(f"stream '{k}' delivered no sample for {self.config.stall_timeout_s:.1f} s")
                        return

    # -- end of an episode -------------------------------------------------------------------------
    def _finish(self, ep: _Episode) -> float:
        """Stop threads, drain encoders, close the writer; returns the end time on the rig clock."""
        clock = getattr(self.rig, "clock", None)
        end_t_ns = clock.now_ns() if clock is not None else time.monotonic_ns()
        ep.end_t_ns = end_t_ns
        for tap in ep.taps.values():
            tap.remove()
        ep.draining.set()
        for t in ep.sources:
            t.join(self.config.join_timeout_s)
        ep.stopping.set()
        drain_s = self.config.pump_drain_timeout_s if self.mode == "pump" else self.config.join_timeout_s
        for name, w in ep.workers.items():
            left = w.finish(drain_s)
            if left:
                ep.logs[name].overflow += left
                log.warning("%s: %d queued %s sample(s) were not written in time", ep.meta.episode_id, left, name)
        if self._flusher is not None:
            self._flusher.join(self.config.join_timeout_s)
        if not ep.writer_closed:
            ep.writer_closed = True
            try:
                ep.writer.close()
            except Exception as err:
                ep.fail(
                    f"closing {ep.folder / EPISODE_MCAP} failed ({err}): the disk may be full; "
                    "the episode is readable up to its last flush"
                )
        return (end_t_ns - ep.meta.start_t_ns) / 1e9

    def save(self, notes: Mapping[str, Any] | None = None) -> EpisodeMeta:
        """End the episode and keep it: ``episode.json`` gets its statistics and ``status = "complete"``;
        ``notes`` (e.g. the task outcome) are merged into its ``notes``.

        When the episode failed (disk full, stalled stream), it is kept with ``status = "failed"`` and the
        error, and :class:`DataError` is raised after the metadata is written.
        """
        ep = self._require_episode()
        if notes:
            ep.meta.notes.update(notes)
        if self.mode == "pump":
            self.pump()  # samples published after the caller's last pump
        try:
            duration_s = self._finish(ep)
            ep.meta.duration_s = max(duration_s, 0.0)
            ep.meta.streams = {k: lg.stats(self.config.stats) for k, lg in ep.logs.items()}
            ep.meta.status = "failed" if ep.error else "complete"
            ep.meta.error = ep.error
            try:
                write_meta(ep.folder, ep.meta)
            except OSError as err:
                raise DataError(
                    f"could not write {ep.folder / 'episode.json'} ({err}); the episode stays marked "
                    "'recording' and a scan will mark it incomplete"
                ) from err
            ep.lock.release()
        finally:
            self._ep = None
        if ep.error:
            raise DataError(f"episode {ep.meta.episode_id} failed and was kept as 'failed': {ep.error}")
        return ep.meta

    def discard(self) -> None:
        """End the episode and delete its folder."""
        ep = self._require_episode()
        try:
            self._finish(ep)
        finally:
            ep.lock.release()
            shutil.rmtree(ep.folder, ignore_errors=True)
            self._ep = None

    def stop(self) -> EpisodeMeta | None:
        """Stop the recorder; an open episode is saved first (never silently lost). Returns its metadata."""
        meta = None
        if self._ep is not None:
            with contextlib.suppress(DataError):
                meta = self.save()
        self._stopped = True
        return meta

    def _require_episode(self) -> _Episode:
        if self._ep is None:
            raise DataError("no episode is recording: call start() first")
        return self._ep

    def __enter__(self) -> Recorder:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: Any) -> None:
        self.stop()
