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

The parts: :mod:`.recorder_config` (what to record), :mod:`.open_episode` (the writer, channels, stream
logs and threads of the episode being recorded), :mod:`.sample_queues` (taps and worker threads) and
:mod:`.stream_writers` (each kind of sample as MCAP messages).
"""

from __future__ import annotations

import contextlib
import queue
import shutil
import threading
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any, Literal

import numpy as np
import numpy.typing as npt

from farm_core.devices.base import Device
from farm_core.errors import ConfigurationError, DataError, DeviceError, StaleSampleError
from farm_core.recording import channels as ch
from farm_core.recording.episode import EPISODE_MCAP, EpisodeLock, EpisodeMeta, StreamStats, next_episode_id, write_meta
from farm_core.recording.open_episode import OpenEpisode
from farm_core.recording.recorder_config import DerivedStream, RecorderConfig
from farm_core.recording.sample_queues import QueueWorker, SampleTap, single
from farm_core.recording.sink_warnings import limit_sink_warnings
from farm_core.recording.stream_writers import (
    derived_writer,
    image_encoder,
    write_arm,
    write_force_gt,
    write_gripper,
    write_guarded,
    write_pose,
)


def _nominal_rate(dev: Device[Any]) -> float | None:
    rate = getattr(dev, "rate_hz", None)
    try:
        return float(rate) if rate else None
    except (TypeError, ValueError):
        return None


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
        self._ep: OpenEpisode | None = None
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
            ep = OpenEpisode(self.config, folder, meta, lock)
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

    def _start_threads(self, ep: OpenEpisode) -> None:
        devices = self.devices()
        for kind in ("camera", "tactile"):
            if kind in devices:
                ep.workers[kind] = QueueWorker(kind, image_encoder(ep, kind), self.config.queue_max, ep.fail)
        for d in self.derived:
            run = derived_writer(ep, d)
            ep.workers[d.name] = QueueWorker(
                d.name,
                single(run),
                self.config.derived_queue_max,
                ep.fail,
                batch_fn=run,
                max_batch=d.max_batch if d.batch_fn is not None else 1,
            )
        for kind, dev in devices.items():
            ep.pump_counts[kind] = dev.sample_count
        ep.open_streams({kind: _nominal_rate(dev) for kind, dev in devices.items()}, self.derived)
        if self.mode == "thread":
            for kind, dev in devices.items():
                if self.config.source == "tap":
                    ep.taps[kind] = SampleTap(dev)
                t = threading.Thread(
                    target=self._source_loop, args=(ep, kind, dev), name=f"rec-src-{kind}", daemon=True
                )
                ep.sources.append(t)
                t.start()
        ep.meta.streams = {k: lg.stats(self.config.stats) for k, lg in ep.logs.items()}
        write_meta(ep.folder, ep.meta)
        self._flusher = threading.Thread(target=self._flush_loop, args=(ep,), name="rec-flush", daemon=True)
        self._flusher.start()

    def _wait_first_samples(self, ep: OpenEpisode) -> None:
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
    def _source_loop(self, ep: OpenEpisode, kind: str, dev: Device[Any]) -> None:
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

    def _check_stall(self, ep: OpenEpisode, kind: str) -> None:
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

    def _dispatch(self, ep: OpenEpisode, kind: str, sample: Any) -> None:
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
                write_force_gt(ep, sample.t_ns, sample.grid_gt_n)
        elif kind == "pose":
            write_pose(ep, sample)
        elif kind == "gripper":
            write_gripper(ep, sample)
        elif kind == "arm":
            write_arm(ep, sample)

    def _hand_on(self, worker: QueueWorker, sample: Any) -> bool:
        """Queue ``sample`` for a worker. In pump mode a full queue makes the stepping thread wait (the
        simulation slows down, nothing is lost); in thread mode the sample is dropped and counted."""
        if self.mode == "pump" and self.config.pump_waits_for_encoders:
            worker.q.put(sample)
            return True
        return worker.offer(sample)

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
            write_guarded(ep, lambda: ep.json_channel(topic).log(ch.json_bytes(payload), log_time=lt))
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

    def _flush_loop(self, ep: OpenEpisode) -> None:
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
    def _finish(self, ep: OpenEpisode) -> float:
        """Stop threads, drain encoders, close the writer; returns the end time on the rig clock."""
        clock = getattr(self.rig, "clock", None)
        end_t_ns = clock.now_ns() if clock is not None else time.monotonic_ns()
        drain_s = self.config.pump_drain_timeout_s if self.mode == "pump" else self.config.join_timeout_s
        ep.finish(end_t_ns, drain_s, self._flusher)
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

    def _require_episode(self) -> OpenEpisode:
        if self._ep is None:
            raise DataError("no episode is recording: call start() first")
        return self._ep

    def __enter__(self) -> Recorder:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: Any) -> None:
        self.stop()
