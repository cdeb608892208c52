"""stream: image streams of the viser live view delivered to one websocket client (fps, latency, CPU).

A task's scripted expert demonstrates in simulation, paced to real time (:class:`ExpertDemo`: the scene a
person watches while recording, so every stream changes); one websocket client speaking viser's wire
protocol (:func:`decode_frame`) records the image updates it receives per stream, and each is traced to the
sample it shows (:mod:`app.bench.stream_delivery`: the view keeps a key of every image it queues).
``fps`` counts, on the source's own frame grid, the samples captured in the window whose image reached the
client, over the wall time those samples span: a 25 Hz sensor whose every frame arrives reads 25.0, and each
lost frame, skipped estimate or second the simulation lost (``DEMO_MAX_LAG_S``) lowers it (``frames_in_window``,
``delivered_in_window``, ``delivered_fraction``). ``received_fps`` is the plain count of updates that arrived
within the window, whichever samples they showed (a 25 Hz stream reads 25 +- a frame there by where the
window starts). The view sends every sample's image by default (``LiveViewConfig.resend_unchanged``), so
that a constant force image is still delivered at the sensor's rate; with ``--skip-unchanged`` it sends
only images that changed (``unchanged_fps``: samples whose image equalled the one shown; ``current_fps``:
on the grid like ``fps``, the samples whose image reached the client or equalled the one it showed).
Capture is when the simulation made the sample (``SimWorld.log_publications``). The targets are checked on
``fps`` and on latency from capture to arrival (``targets``), and also on ``current_fps``
(``targets_on_current_images``).
``thread_cpu_cores`` breaks the process's CPU down by thread name.
CPU cost is the process's CPU while streaming minus a baseline of the same demonstration without the view;
because other programs share the machine, the report also gives the machine's load, the share of a core a
runnable thread gets (``cpu_share_per_thread`` = cores / max(load, cores)), and the CPU cost per received
frame of the view's and viser's own threads (``server_cpu_ms_per_frame``, measured per thread, so the
simulation's share does not blur it) and the frames one free core could stream at that cost.
"""

from __future__ import annotations

import argparse
import asyncio
import bisect
import logging
import os
import shutil
import tempfile
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import msgspec
import psutil
import viser
import zstandard
from websockets.asyncio.client import ClientConnection, connect

from app.bench.stream_delivery import delivery_in_window, match_arrivals
from app.cli.arguments import non_negative_float
from app.cli.output import progress
from app.live.config import LiveViewConfig
from app.live.runtime_view import RigOnlyRuntime
from app.live.streams import IMAGE_STREAMS
from app.live.view import LiveView
from farm_core.errors import CommunicationError, DeviceError
from farm_core.eval.episode import EpisodeHook, EpisodeLoop
from farm_core.force.estimator import FEATS_DEVICE_ENV, default_threads, feats_device
from sim.recording import derived_streams, disconnect_sensors, sim_recording_rig
from sim.rig import parse_sim_settings
from sim.tasks.env import EnvConfig, TaskEnv
from sim.tasks.registry import task_entry

log = logging.getLogger(__name__)

#: the targets of issue 9 (one client, each image stream)
TARGET_FPS = 25.0
TARGET_P95_LATENCY_MS = 100.0
#: after the window, how long the client keeps receiving so the window's last samples can arrive (s)
ARRIVAL_TAIL_S = 1.0
#: how far the demonstration may fall behind real time before its schedule restarts from the present and
#: the time counts as lost (s): beyond the latency target, a late sample is one a real-time sensor missed
DEMO_MAX_LAG_S = 0.1


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--seconds", type=float, default=10.0, help="measurement window")
    parser.add_argument("--baseline-seconds", type=float, default=4.0, help="CPU baseline without the view")
    parser.add_argument("--warmup-seconds", type=float, default=3.0, help="connection and first scene")
    parser.add_argument("--port", type=int, default=0, help="viser port (0: pick a free one)")
    parser.add_argument("--task", default="grape", help="the task whose scripted expert the view watches")
    parser.add_argument("--camera-width", type=int, default=848)
    parser.add_argument("--camera-height", type=int, default=480)
    parser.add_argument(
        "--no-feats", action="store_true", help="show the simulator's ground-truth force even when FEATS weights exist"
    )
    parser.add_argument(
        "--feats-threads",
        type=int,
        default=None,
        help="CPU threads of the view's FEATS estimator (default: the estimator's, the cores minus one)",
    )
    parser.add_argument(
        "--feats-device",
        default=None,
        help="where the lab's FEATS estimator runs: auto, cpu, cuda or cuda:N (default: $FARM_FEATS_DEVICE, "
        "else auto: CUDA when present)",
    )
    parser.add_argument(
        "--feats-workers",
        type=int,
        default=None,
        help="tactile frames the view estimates at once (default: LiveViewConfig.feats_workers)",
    )
    parser.add_argument(
        "--feats-max-wait",
        type=non_negative_float,
        default=None,
        metavar="S",
        help="how long a tactile frame may wait for the view's estimator before a newer one takes its place"
        " (default: LiveViewConfig.feats_max_wait_s; 0: the newest frame only)",
    )
    parser.add_argument(
        "--thread-nice",
        type=int,
        default=None,
        help="nice increment of the view's threads (default: LiveViewConfig.thread_nice; 0: the rig's priority)",
    )
    parser.add_argument(
        "--record",
        action="store_true",
        help="record the demonstration during the measurement, as a person does while watching (the recorder's"
        " FEATS force and ArUco width streams run too)",
    )
    unchanged = parser.add_mutually_exclusive_group()
    unchanged.add_argument(
        "--resend-unchanged",
        dest="resend_unchanged",
        action="store_const",
        const=True,
        default=None,
        help="the view sends every sample's image, also one equal to the last sent (the default of"
        " LiveViewConfig.resend_unchanged)",
    )
    unchanged.add_argument(
        "--skip-unchanged",
        dest="resend_unchanged",
        action="store_const",
        const=False,
        help="the view does not send an image equal to the last one sent",
    )
    flush = parser.add_mutually_exclusive_group()
    flush.add_argument(
        "--flush-images",
        dest="flush_images",
        action="store_const",
        const=True,
        default=None,
        help="the view sends each sample's images at once (the default of LiveViewConfig.flush_images)",
    )
    flush.add_argument(
        "--window-images",
        dest="flush_images",
        action="store_const",
        const=False,
        help="the view leaves its images to viser's message windows (up to 1/60 s after the last went out)",
    )


def decode_frame(frame: bytes) -> list[dict[str, Any]]:
    """The messages of one server->client websocket frame of viser 1.x.

    Layout: 8 bytes msgpack length, 8 bytes zstd length (little endian), the zstd-compressed msgpack of
    ``{"messages": [...], ...}``, then raw binary buffers (not decoded here).
    """
    inner_len = int.from_bytes(frame[0:8], "little")
    comp_len = int.from_bytes(frame[8:16], "little")
    inner = zstandard.ZstdDecompressor().decompress(frame[16 : 16 + comp_len], max_output_size=inner_len)
    payload = msgspec.msgpack.decode(inner)
    return list(payload.get("messages", ()))


def encode_message(type_name: str, **fields: Any) -> bytes:
    """A client->server viser message (msgpack of the message's fields and its ``type``)."""
    return msgspec.msgpack.encode({**fields, "type": type_name})


@dataclass
class ViserClient:
    """A websocket client of a viser server on its own thread; records message arrivals.

    ``on_message(msg, arrival_ns)`` is called for every decoded message on the client's thread.
    """

    url: str
    on_message: Callable[[dict[str, Any], int], None]
    connected: threading.Event = field(default_factory=threading.Event)
    _stop: threading.Event = field(default_factory=threading.Event)
    _loop: asyncio.AbstractEventLoop | None = None
    _ws: ClientConnection | None = None
    _thread: threading.Thread | None = None
    error: BaseException | None = None

    @property
    def native_id(self) -> int | None:
        """The OS thread id of the client's thread (to leave it out of server CPU figures)."""
        return self._thread.native_id if self._thread is not None else None

    def start(self, timeout_s: float = 10.0) -> ViserClient:
        self._thread = threading.Thread(target=lambda: asyncio.run(self._run()), name="viser-client", daemon=True)
        self._thread.start()
        if not self.connected.wait(timeout_s):
            raise TimeoutError(f"no websocket connection to {self.url} within {timeout_s} s: {self.error}")
        return self

    async def _run(self) -> None:
        self._loop = asyncio.get_running_loop()
        try:
            subprotocol = f"viser-v{viser.__version__}"
            async with connect(self.url, subprotocols=[subprotocol], max_size=None) as ws:  # type: ignore[list-item]
                self._ws = ws
                # a browser reports its viewport camera first; viser counts a client as connected from then on
                await ws.send(
                    encode_message(
                        "ViewerCameraMessage",
                        wxyz=(1.0, 0.0, 0.0, 0.0),
                        position=(1.0, -1.0, 1.0),
                        fov=1.0,
                        near=0.01,
                        far=100.0,
                        image_height=720,
                        image_width=1280,
                        look_at=(0.0, 0.0, 0.0),
                        up_direction=(0.0, 0.0, 1.0),
                    )
                )
                self.connected.set()
                while not self._stop.is_set():
                    try:
                        raw = await asyncio.wait_for(ws.recv(), timeout=0.2)
                    except TimeoutError:
                        continue
                    if not isinstance(raw, bytes):
                        continue
                    now = time.monotonic_ns()
                    for msg in decode_frame(raw):
                        self.on_message(msg, now)
        except Exception as err:
            self.error = err

    def send(self, type_name: str, **fields: Any) -> None:
        """Send one message to the server (as a browser does when a control changes)."""
        if self._loop is None or self._ws is None:
            raise RuntimeError("the client is not connected")
        ws = self._ws
        fut = asyncio.run_coroutine_threadsafe(ws.send(encode_message(type_name, **fields)), self._loop)
        fut.result(timeout=5.0)

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)


def image_arrivals(
    view: LiveView,
) -> tuple[dict[str, list[tuple[int, int]]], Callable[[dict[str, Any], int], None]]:
    """Per stream, the image updates received as ``(arrival host ns, key)`` (the key as the view computes
    it, :class:`app.live.streams.SentImage`), and the client callback that fills them."""
    uuids = {h._impl.uuid: name for name, h in view.image_handles().items()}
    arrivals: dict[str, list[tuple[int, int]]] = {k: [] for k in IMAGE_STREAMS}

    def on_message(msg: dict[str, Any], now_ns: int) -> None:
        if msg.get("type") != "GuiUpdateMessage":
            return
        stream = uuids.get(str(msg.get("uuid")))
        data = (msg.get("updates") or {}).get("_data")
        if stream is not None and isinstance(data, bytes):
            arrivals[stream].append((now_ns, hash(data)))

    return arrivals, on_message


class ExpertDemo:
    """A task's scripted expert demonstrating in its own simulated world, paced to real time, episode after
    episode (the scene a person watches while recording): ``rig`` carries the camera, tactile sensor, pose
    tracker and gripper of that world (``rig.extras["world"]``), as the expert recordings use them.

    The pacing is one schedule across episodes (a reset takes under a millisecond and the sim clock runs on);
    :meth:`wall_ns_of` gives the host time at which the schedule has a sample of sim time captured. When the
    simulation falls more than ``max_lag_s`` behind, the schedule restarts from the present and the lost
    wall time is added to ``behind_s``; a smaller lag is caught up, and shows in how late samples arrive
    against the schedule.
    """

    def __init__(
        self,
        task: str = "grape",
        camera_width: int = 848,
        camera_height: int = 480,
        seed: int = 0,
        max_lag_s: float = DEMO_MAX_LAG_S,
    ) -> None:
        entry = task_entry(task)
        self.env = TaskEnv(entry.make_task(), EnvConfig(render_images=False, tactile_grid=False))
        settings = parse_sim_settings({"camera_width": camera_width, "camera_height": camera_height})
        self.expert = entry.make_expert()
        self.seed = seed
        self.max_lag_s = max_lag_s
        self.episodes = 0
        #: physics stepped slower than real time by this much in all (s; a loaded machine)
        self.behind_s = 0.0
        #: (sim ns, host monotonic ns) from which the schedule runs, one per restart, oldest first
        self._anchors: list[tuple[int, int]] = []
        self._anchors_lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        #: what stopped the demonstration before close() (a failed render, a task error); None while it runs
        self.error: BaseException | None = None
        self.rig = sim_recording_rig(self.env, settings)
        self._published = self.env.world.log_publications()

    def start(self) -> ExpertDemo:
        self._thread = threading.Thread(target=self._run, name="expert-demo", daemon=True)
        self._thread.start()
        return self

    def wall_ns_of(self, sim_ns: int) -> int:
        """The host monotonic time (ns) at which the real-time schedule captures sim time ``sim_ns``."""
        with self._anchors_lock:
            anchors = list(self._anchors)
        if not anchors:
            raise RuntimeError("the demonstration has not started")
        i = max(0, bisect.bisect_right([a[0] for a in anchors], sim_ns) - 1)
        sim0, wall0 = anchors[i]
        return wall0 + (sim_ns - sim0)

    def published_ns_of(self, device: str) -> Callable[[int], int | None]:
        """A lookup of the host monotonic time (ns) at which the simulation made ``device``'s sample of a
        sim time (None for a time it made none at, or one older than its log), as the log stood when called."""
        times = {sim_ns: host_ns for name, sim_ns, host_ns in list(self._published) if name == device}
        return times.get

    def _anchor(self, sim_ns: int) -> tuple[int, int]:
        anchor = (sim_ns, time.monotonic_ns())
        with self._anchors_lock:
            self._anchors.append(anchor)
        return anchor

    def check(self) -> None:
        """Raise :class:`DeviceError` when the demonstration stopped on an error: the streams it feeds
        stopped with it, and a measurement of them would read as the view's fault."""
        if self.error is not None:
            raise DeviceError(f"the simulated demonstration stopped: {type(self.error).__name__}: {self.error}")

    def _run(self) -> None:
        try:
            self._demonstrate()
        except Exception as err:
            self.error = err
            log.exception("the simulated demonstration stopped")

    def _demonstrate(self) -> None:
        loop = EpisodeLoop(self.env, self.expert, [_RealTimePacing(self)], stop=self._stop)
        while not self._stop.is_set():
            loop.start(self.seed + self.episodes)
            loop.run()
            self.episodes += 1

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=10.0)
        disconnect_sensors(self.rig)
        self.env.close()


class _RealTimePacing(EpisodeHook):
    """Holds the demonstration to real time after every step (see :class:`ExpertDemo`): one schedule
    across episodes, restarted from the present when the simulation falls too far behind."""

    def __init__(self, demo: ExpertDemo) -> None:
        self.demo = demo
        self.world = demo.env.world
        self.max_lag_ns = round(demo.max_lag_s * 1e9)
        self.sim0, self.wall0 = demo._anchor(self.world.now_ns())

    def after_step(self, obs: dict[str, Any], info: dict[str, Any]) -> None:
        demo, world = self.demo, self.world
        ahead_ns = (world.now_ns() - self.sim0) - (time.monotonic_ns() - self.wall0)
        if ahead_ns > 0:
            demo._stop.wait(ahead_ns / 1e9)
        elif ahead_ns < -self.max_lag_ns:  # cannot keep up: carry on from here
            demo.behind_s += -ahead_ns / 1e9
            self.sim0, self.wall0 = demo._anchor(world.now_ns())


class _BenchRecording:
    """The demonstration recorded while it streams, as the lab does (thread mode, the derived streams on)."""

    def __init__(self, rig: Any, task: str) -> None:
        from farm_core.recording import Recorder, RecorderConfig

        self.missing: list[str] = []
        self.root = Path(tempfile.mkdtemp(prefix="farm-bench-stream-"))
        self.recorder = Recorder(
            rig,
            self.root,
            RecorderConfig(required=("camera", "tactile", "pose"), record_arm=False),
            derived=derived_streams(rig, False, False, self.missing),
        )
        self.recorder.start(task=task, operator="bench stream")

    @property
    def estimator(self) -> Any:
        """The recorder's FEATS estimator (the process's shared one for the rig's tactile sensor)."""
        from farm_core.force.pipeline import TactileForcePipeline

        return TactileForcePipeline.for_sensor(self.recorder.rig.tactile).estimator

    def abandon(self) -> None:
        """Discard an episode still open and remove the folder (nothing to do after :meth:`finish`)."""
        if self.recorder.recording:
            self.recorder.discard()
        self.recorder.stop()
        shutil.rmtree(self.root, ignore_errors=True)

    def finish(self) -> dict[str, Any]:
        """Save the episode and report each stream's count, rate and dropped frames; the folder is removed."""
        try:
            try:
                meta = self.recorder.save()
            finally:
                self.recorder.stop()
            return {
                "streams": {
                    name: {"count": st.count, "rate_hz": round(st.rate_hz, 2), "dropped_frames": st.dropped_frames}
                    for name, st in meta.streams.items()
                },
                "missing": self.missing,
            }
        finally:
            shutil.rmtree(self.root, ignore_errors=True)


def _feats_counts(view: LiveView, recording: _BenchRecording | None) -> dict[str, int]:
    """Forward passes and shared frames of the FEATS estimators of the live view and the recorder (one
    estimator when they share it, as with the defaults)."""
    pipe = view.feats_pipeline
    estimators = {id(e): e for e in (pipe.estimator if pipe is not None else None,) if e is not None}
    if recording is not None:
        estimators.setdefault(id(recording.estimator), recording.estimator)
    return {
        "computed": sum(e.frames_computed for e in estimators.values()),
        "shared": sum(e.frames_shared for e in estimators.values()),
    }


def _cpu_s(proc: psutil.Process) -> float:
    c = proc.cpu_times()
    return float(c.user + c.system)


def _thread_cpu_s(proc: psutil.Process, exclude: set[int]) -> dict[int, float]:
    """CPU seconds (user + system) of each thread of ``proc`` whose id is not in ``exclude``."""
    return {t.id: float(t.user_time + t.system_time) for t in proc.threads() if t.id not in exclude}


def _recorder_thread_ids() -> set[int]:
    """OS thread ids of the recorder's threads running now (named ``rec-*``, see farm_core.recording)."""
    return {t.native_id for t in threading.enumerate() if t.name.startswith("rec-") and t.native_id is not None}


def _cpu_by_thread_name(before: dict[int, float], after: dict[int, float], elapsed_s: float) -> dict[str, float]:
    """Cores used per Python thread name between two :func:`_thread_cpu_s` readings; threads Python did not
    start (OpenVINO's and OpenCV's workers, Mesa's rasteriser) are summed under ``native``."""
    names = {t.native_id: t.name for t in threading.enumerate() if t.native_id is not None}
    out: dict[str, float] = {}
    for tid, cpu in after.items():
        name = names.get(tid, "native")
        out[name] = out.get(name, 0.0) + (cpu - before.get(tid, 0.0)) / elapsed_s
    return {k: round(v, 3) for k, v in sorted(out.items(), key=lambda kv: -kv[1]) if v >= 0.0005}


def _host_cpu_shares(before: Any, after: Any) -> dict[str, float | None]:
    """Shares of the machine's CPU time between two ``psutil.cpu_times()`` readings that were idle (with
    I/O wait where reported) and stolen (None where the platform does not report it)."""
    # Linux counts guest time inside user time as well
    counted = [f for f in after._fields if f not in ("guest", "guest_nice")]
    total = sum(getattr(after, f) - getattr(before, f) for f in counted)

    def share(*fields: str) -> float | None:
        present = [f for f in fields if f in counted]
        if total <= 0 or not present:
            return None
        return sum(getattr(after, f) - getattr(before, f) for f in present) / total

    return {"idle": share("idle", "iowait"), "steal": share("steal")}


def run(args: argparse.Namespace) -> dict[str, Any]:
    if args.feats_device is not None:
        feats_device(args.feats_device)  # a bad name fails here, before the simulation starts
        # the process-wide choice, so that the view's estimator and the recorder's are one
        os.environ[FEATS_DEVICE_ENV] = args.feats_device
    proc = psutil.Process()
    progress(f"scripted expert demonstrating '{args.task}' in real time")
    demo = ExpertDemo(args.task, args.camera_width, args.camera_height).start()
    rig = demo.rig
    try:
        progress(f"baseline: the demonstration without the live view for {args.baseline_seconds:.0f} s")
        c0, t0 = _cpu_s(proc), time.monotonic()
        time.sleep(args.baseline_seconds)
        base_cpu = (_cpu_s(proc) - c0) / (time.monotonic() - t0)
        demo.check()

        before_view = {t.id for t in proc.threads()}  # the simulation's and the main thread
        view_cfg = LiveViewConfig(
            port=args.port or 0,
            use_feats=not args.no_feats,
            feats_threads=args.feats_threads,
            **({} if args.resend_unchanged is None else {"resend_unchanged": args.resend_unchanged}),
            **({} if args.thread_nice is None else {"thread_nice": args.thread_nice}),
            **({} if args.flush_images is None else {"flush_images": args.flush_images}),
            **({} if args.feats_workers is None else {"feats_workers": args.feats_workers}),
            **({} if args.feats_max_wait is None else {"feats_max_wait_s": args.feats_max_wait}),
        )
        view = LiveView(RigOnlyRuntime(rig), view_cfg)
        recording: _BenchRecording | None = None
        try:
            arrivals, on_message = image_arrivals(view)
            client = ViserClient(f"ws://127.0.0.1:{view.port}", on_message).start()
            not_view = before_view | ({client.native_id} if client.native_id else set())
            time.sleep(args.warmup_seconds)
            deadline = time.monotonic() + 180.0
            while "while FEATS loads" in view.force_source.detail and time.monotonic() < deadline:
                time.sleep(0.5)  # measure one force path, not the switch from ground truth to FEATS
            recording = _BenchRecording(rig, args.task) if args.record else None
            # the recorder's threads are the recording's cost, not the view's: counted on their own
            recorder_ids = _recorder_thread_ids() if recording is not None else set()
            not_view |= recorder_ids
            feats = _feats_counts(view, recording)
            skipped0 = view.feats_skipped
            during = " while recording" if recording is not None else ""
            progress(f"streaming to one websocket client for {args.seconds:.0f} s{during}")
            load0 = os.getloadavg()[0]
            host0 = psutil.cpu_times()
            c0, t0 = _cpu_s(proc), time.monotonic()
            threads0 = _thread_cpu_s(proc, not_view)
            all0 = _thread_cpu_s(proc, set())
            recorder0 = sum(v for k, v in all0.items() if k in recorder_ids)
            produced0 = {k: d.sample_count for k, d in (("camera", rig.camera), ("tactile", rig.tactile)) if d}
            start_ns, dev_start_ns = time.monotonic_ns(), rig.clock.now_ns()
            time.sleep(args.seconds)
            elapsed = time.monotonic() - t0
            view_cpu = (_cpu_s(proc) - c0) / elapsed
            threads1 = _thread_cpu_s(proc, not_view)
            all1 = _thread_cpu_s(proc, set())
            by_name = _cpu_by_thread_name(all0, all1, elapsed)
            recorder_cpu = (sum(v for k, v in all1.items() if k in recorder_ids) - recorder0) / elapsed
            # the view's and viser's threads (new ones count from zero): the streaming cost itself
            view_threads_cpu = sum(v - threads0.get(k, 0.0) for k, v in threads1.items()) / elapsed
            end_ns, dev_end_ns = time.monotonic_ns(), rig.clock.now_ns()
            produced = {
                k: (d.sample_count - produced0[k]) / elapsed
                for k, d in (("camera", rig.camera), ("tactile", rig.tactile))
                if d
            }
            load1 = os.getloadavg()[0]
            host = _host_cpu_shares(host0, psutil.cpu_times())
            feats_frames = {k: (v - feats[k]) / elapsed for k, v in _feats_counts(view, recording).items()}
            feats_skipped = view.feats_skipped - skipped0
            recorded = recording.finish() if recording is not None else None
            demo.check()
            time.sleep(max(0.0, ARRIVAL_TAIL_S - (time.monotonic_ns() - end_ns) / 1e9))
            client.close()
            if client.error is not None:  # a dead client would read as images the view did not deliver
                err = client.error
                raise CommunicationError(
                    f"the bench's websocket client stopped during the measurement: {type(err).__name__}: {err}"
                )
            streams: dict[str, Any] = {}
            for name in IMAGE_STREAMS:
                device = rig.camera if name == "wrist" else rig.tactile
                assert device is not None
                period_ns = round(1e9 / device.rate_hz)  # the simulated publisher's own period
                sends, unchanged = view.streams.recent(name)  # copied: the view is still streaming
                matching = match_arrivals(sends, arrivals[name])
                # the window's samples: captured from the start on, and a period before the end at the latest
                # (so the last one was certainly captured while the bench measured)
                window = (dev_start_ns, dev_end_ns - period_ns)
                made = demo.published_ns_of(device.name)
                stream = delivery_in_window(
                    matching, sends, period_ns, window, demo.wall_ns_of, made, [dev for _t, dev in unchanged]
                )
                got = [t for t, _key in arrivals[name] if start_ns <= t <= end_ns]
                same = [t for t, _dev in unchanged if start_ns <= t <= end_ns]
                stream.update(
                    # image updates that arrived in the measurement's wall-clock window, whichever sample
                    # they showed (a 25 Hz source reads 25 +- a frame over the window here)
                    received_fps=len(got) / elapsed,
                    received=len(got),
                    # updates received in the window that no recorded send explains (0 unless the view's
                    # record overflowed)
                    unmatched=sum(1 for t in matching.unmatched_ns if t >= start_ns),
                    # samples whose image equalled the one the client already showed (not sent unless
                    # resend_unchanged)
                    unchanged_fps=len(same) / elapsed,
                )
                streams[name] = stream
            force_source = view.force_source.detail
            pipe = view.feats_pipeline
            feats_on = str(pipe.estimator.device) if pipe is not None else None
        finally:
            if recording is not None:
                recording.abandon()  # after an error before finish(): no recorder threads or folder left
            view.close()
    finally:
        demo.close()
    fps_ok = all(s["fps"] >= TARGET_FPS for s in streams.values())
    lat_ok = all(
        s["p95_latency_ms"] is not None and s["p95_latency_ms"] <= TARGET_P95_LATENCY_MS for s in streams.values()
    )
    # the same targets read on what the client shows: each sample's image sent, or equal to the one shown
    current_ok = all(s["current_fps"] >= TARGET_FPS for s in streams.values())
    sent_lat_ok = all(
        s["p95_latency_ms"] <= TARGET_P95_LATENCY_MS for s in streams.values() if s["p95_latency_ms"] is not None
    )
    n_cpu = psutil.cpu_count() or 1
    load = (load0 + load1) / 2
    frames_per_s = sum(s["received_fps"] for s in streams.values())
    cost = view_cpu - base_cpu
    return {
        "bench": "stream",
        "seconds": args.seconds,
        "camera_resolution": [args.camera_width, args.camera_height],
        "force_source": force_source,
        "resend_unchanged": view_cfg.resend_unchanged,
        "flush_images": view_cfg.flush_images,
        "thread_nice": view_cfg.thread_nice,
        "feats_workers": view_cfg.feats_workers,
        "feats_max_wait_s": view_cfg.feats_max_wait_s,
        "feats_threads": view_cfg.feats_threads or default_threads(),
        "feats_device": feats_on,
        "streams": streams,
        "server_cpu_baseline_cores": base_cpu,
        "server_cpu_streaming_cores": view_cpu,
        "server_cpu_cost_cores": cost,
        # CPU of the view's own threads and viser's (encoding, websocket), measured per thread
        "view_threads_cpu_cores": view_threads_cpu,
        # CPU of the recorder's threads with --record (in server_cpu_cost_cores, not in the view's), else None
        "recorder_threads_cpu_cores": recorder_cpu if recording is not None else None,
        # every thread of the process while streaming (the simulation and the bench's client too), by name
        "thread_cpu_cores": by_name,
        "server_cpu_ms_per_frame": 1000.0 * view_threads_cpu / frames_per_s if frames_per_s > 0 else None,
        # frames per second one free core could stream at that cost (the load-independent figure)
        "frames_per_core_s": frames_per_s / view_threads_cpu if view_threads_cpu > 0 else None,
        "load_average_1min": load,
        # the whole machine's CPU time over the window: idle, and stolen by the hypervisor for other guests
        # (a shared host at a busy hour: the cores this process could not have had)
        "host_cpu_idle_fraction": host["idle"],
        "host_cpu_steal_fraction": host["steal"],
        # the share of a core a runnable thread gets on a machine this loaded (1.0 on an idle machine)
        "cpu_share_per_thread": n_cpu / max(load, float(n_cpu)),
        "task": args.task,
        "produced_fps": produced,
        # forward passes of the FEATS estimator per second, and frames whose estimate was shared (the live
        # view and the recorder read the same frames)
        "feats_frames_per_s": feats_frames,
        # tactile frames the view's estimator had no time for during the window (each costs a force image)
        "feats_skipped": feats_skipped,
        "recording": recorded,
        "sim_behind_realtime_s": demo.behind_s,
        "episodes": demo.episodes,
        "targets": {"fps>=25": fps_ok, "p95_latency_ms<=100": lat_ok},
        "targets_on_current_images": {"current_fps>=25": current_ok, "p95_latency_ms<=100 where sent": sent_lat_ok},
        "machine": f"{n_cpu} CPU, {round(psutil.virtual_memory().total / 2**30)} GiB",
    }
