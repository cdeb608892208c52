"""stream: image streams of the viser live view delivered to one websocket client (fps, latency, CPU).

A task's scripted expert demonstrates in simulation, paced to real time
(:class:`~app.bench.expert_demo.ExpertDemo`: the scene a person watches while recording, so every stream
changes); one websocket client speaking viser's wire protocol (:mod:`app.bench.viser_client`) records the
image updates it receives per stream, and each is traced to the sample it shows
(:mod:`app.bench.stream_delivery`: the view keeps a key of every image it queues).
``fps`` counts, on the source's own frame grid, the samples captured in the window whose image reached the
client, over the wall time those samples span: a 25 Hz sensor whose every frame arrives reads 25.0, and each
lost frame, skipped estimate or second the simulation lost (``expert_demo.DEMO_MAX_LAG_S``) lowers it
(``frames_in_window``, ``delivered_in_window``, ``delivered_fraction``). ``received_fps`` is the plain count
of updates that arrived within the window, whichever samples they showed (a 25 Hz stream reads 25 +- a frame
there by where the window starts). The view sends every sample's image by default
(``LiveViewConfig.resend_unchanged``), so that a constant force image is still delivered at the sensor's
rate; with ``--skip-unchanged`` it sends only images that changed (``unchanged_fps``: samples whose image
equalled the one shown; ``current_fps``: on the grid like ``fps``, the samples whose image reached the
client or equalled the one it showed). Capture is when the simulation made the sample
(``SimWorld.log_publications``). The targets are checked on ``fps`` and on latency from capture to arrival
(``targets``), and also on ``current_fps`` (``targets_on_current_images``).
``thread_cpu_cores`` breaks the process's CPU down by thread name.
CPU cost is the process's CPU while streaming minus a baseline of the same demonstration without the view;
because other programs share the machine, the report also gives the machine's load, the share of a core a
runnable thread gets (``cpu_share_per_thread`` = cores / max(load, cores)), and the CPU cost per received
frame of the view's and viser's own threads (``server_cpu_ms_per_frame``, measured per thread, so the
simulation's share does not blur it) and the frames one free core could stream at that cost.
"""

from __future__ import annotations

import argparse
import os
import time
from dataclasses import dataclass
from typing import Any

import psutil

from app.bench.cpu_usage import cpu_by_thread_name, cpu_s, host_cpu_shares, recorder_thread_ids, thread_cpu_s
from app.bench.expert_demo import ExpertDemo
from app.bench.stream_delivery import delivery_in_window, match_arrivals
from app.bench.stream_recording import BenchRecording
from app.bench.viser_client import ViserClient, image_arrivals
from app.cli.arguments import non_negative_float
from app.cli.output import progress
from app.live.config import LiveViewConfig
from app.live.runtime_view import RigOnlyRuntime
from app.live.streams import IMAGE_STREAMS
from app.live.view import LiveView
from farm_core.errors import CommunicationError
from farm_core.force.estimator import default_threads, feats_device

#: the targets of issue 9 (one client, each image stream)
TARGET_FPS = 25.0
TARGET_P95_LATENCY_MS = 100.0
#: after the window, how long the client keeps receiving so the window's last samples can arrive (s)
ARRIVAL_TAIL_S = 1.0


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The bench's command-line options."""
    parser.add_argument("--seconds", type=float, default=10.0, help="measurement window")
    parser.add_argument("--baseline-seconds", type=float, default=4.0, help="CPU baseline without the view")
    parser.add_argument("--warmup-seconds", type=float, default=3.0, help="connection and first scene")
    parser.add_argument("--port", type=int, default=0, help="viser port (0: pick a free one)")
    parser.add_argument("--task", default="grape", help="the task whose scripted expert the view watches")
    parser.add_argument("--camera-width", type=int, default=848)
    parser.add_argument("--camera-height", type=int, default=480)
    _add_feats_arguments(parser)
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
    _add_image_sending_arguments(parser)


def _add_feats_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of the view's FEATS estimator."""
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


def _add_image_sending_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of how the view sends its images."""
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


def _feats_counts(view: LiveView, recording: BenchRecording | None) -> dict[str, int]:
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


@dataclass
class _Window:
    """What the bench read over the measurement window (CPU in cores, rates per second, times in ns)."""

    elapsed_s: float
    start_ns: int
    end_ns: int
    dev_start_ns: int
    dev_end_ns: int
    view_cpu: float
    view_threads_cpu: float
    recorder_cpu: float | None
    by_name: dict[str, float]
    produced: dict[str, float]
    load0: float
    load1: float
    host: dict[str, float | None]
    feats_frames: dict[str, float]
    feats_skipped: int


@dataclass
class _Measurement:
    """The window's readings, each image stream's delivery, and how the view's force images were made."""

    window: _Window
    streams: dict[str, Any]
    recorded: dict[str, Any] | None
    force_source: str
    feats_on: str | None


def run(args: argparse.Namespace) -> dict[str, Any]:
    """Run the bench as ``args`` (:func:`add_arguments`) say; returns the report (see the module docstring)."""
    if args.feats_device is not None:
        feats_device(args.feats_device)  # a bad name fails here, before the simulation starts
    proc = psutil.Process()
    progress(f"scripted expert demonstrating '{args.task}' in real time")
    demo = ExpertDemo(args.task, args.camera_width, args.camera_height).start()
    try:
        progress(f"baseline: the demonstration without the live view for {args.baseline_seconds:.0f} s")
        c0, t0 = cpu_s(proc), time.monotonic()
        time.sleep(args.baseline_seconds)
        base_cpu = (cpu_s(proc) - c0) / (time.monotonic() - t0)
        demo.check()
        view_cfg = _view_config(args)
        measured = _measure_view(args, proc, demo, view_cfg)
    finally:
        demo.close()
    return _report(args, view_cfg, demo, base_cpu, measured)


def _view_config(args: argparse.Namespace) -> LiveViewConfig:
    """The live view's settings: the options given, LiveViewConfig's defaults for the others."""
    return LiveViewConfig(
        port=args.port or 0,
        use_feats=not args.no_feats,
        feats_threads=args.feats_threads,
        feats_device=args.feats_device,
        **({} if args.resend_unchanged is None else {"resend_unchanged": args.resend_unchanged}),
        **({} if args.thread_nice is None else {"thread_nice": args.thread_nice}),
        **({} if args.flush_images is None else {"flush_images": args.flush_images}),
        **({} if args.feats_workers is None else {"feats_workers": args.feats_workers}),
        **({} if args.feats_max_wait is None else {"feats_max_wait_s": args.feats_max_wait}),
    )


def _measure_view(
    args: argparse.Namespace, proc: psutil.Process, demo: ExpertDemo, view_cfg: LiveViewConfig
) -> _Measurement:
    """Open the live view on the demonstration's rig, connect one client, and measure what it delivers over
    ``args.seconds`` (recording meanwhile with ``args.record``); the view and the recording are closed after."""
    rig = demo.rig
    before_view = {t.id for t in proc.threads()}  # the simulation's and the main thread
    view = LiveView(RigOnlyRuntime(rig), view_cfg)
    recording: BenchRecording | None = None
    try:
        arrivals, on_message = image_arrivals(view)
        client = ViserClient(f"ws://127.0.0.1:{view.port}", on_message).start()
        not_view = before_view | ({client.native_id} if client.native_id else set())
        time.sleep(args.warmup_seconds)
        deadline = time.monotonic() + 180.0
        while "while FEATS loads" in view.force_source.detail and time.monotonic() < deadline:
            time.sleep(0.5)  # measure one force path, not the switch from ground truth to FEATS
        # the view's and the recorder's estimator on the same device: the process's one shared estimator
        recording = BenchRecording(rig, args.task, feats_device=args.feats_device) if args.record else None
        # the recorder's threads are the recording's cost, not the view's: counted on their own
        recorder_ids = recorder_thread_ids() if recording is not None else set()
        window = _measure_window(args.seconds, proc, demo, view, recording, not_view | recorder_ids, recorder_ids)
        recorded = recording.finish() if recording is not None else None
        demo.check()
        time.sleep(max(0.0, ARRIVAL_TAIL_S - (time.monotonic_ns() - window.end_ns) / 1e9))
        client.close()
        if client.error is not None:  # a dead client would read as images the view did not deliver
            err = client.error
            raise CommunicationError(
                f"the bench's websocket client stopped during the measurement: {type(err).__name__}: {err}"
            )
        streams = {name: _stream_delivery(name, demo, view, arrivals[name], window) for name in IMAGE_STREAMS}
        pipe = view.feats_pipeline
        feats_on = str(pipe.estimator.device) if pipe is not None else None
        return _Measurement(window, streams, recorded, view.force_source.detail, feats_on)
    finally:
        if recording is not None:
            recording.abandon()  # after an error before finish(): no recorder threads or folder left
        view.close()


def _measure_window(
    seconds: float,
    proc: psutil.Process,
    demo: ExpertDemo,
    view: LiveView,
    recording: BenchRecording | None,
    not_view: set[int],
    recorder_ids: set[int],
) -> _Window:
    """Stream for ``seconds`` and read the CPU of the process, of the view's threads (all but ``not_view``)
    and of the recorder's (``recorder_ids``), the rates the sensors produced, and the FEATS counts."""
    rig = demo.rig
    feats = _feats_counts(view, recording)
    skipped0 = view.feats_skipped
    during = " while recording" if recording is not None else ""
    progress(f"streaming to one websocket client for {seconds:.0f} s{during}")
    load0 = os.getloadavg()[0]
    host0 = psutil.cpu_times()
    c0, t0 = cpu_s(proc), time.monotonic()
    threads0 = thread_cpu_s(proc, not_view)
    all0 = thread_cpu_s(proc, set())
    recorder0 = sum(v for k, v in all0.items() if k in recorder_ids)
    produced0 = {k: d.sample_count for k, d in (("camera", rig.camera), ("tactile", rig.tactile)) if d}
    start_ns, dev_start_ns = time.monotonic_ns(), rig.clock.now_ns()
    time.sleep(seconds)
    elapsed = time.monotonic() - t0
    view_cpu = (cpu_s(proc) - c0) / elapsed
    threads1 = thread_cpu_s(proc, not_view)
    all1 = thread_cpu_s(proc, set())
    by_name = cpu_by_thread_name(all0, all1, elapsed)
    recorder_cpu = (sum(v for k, v in all1.items() if k in recorder_ids) - recorder0) / elapsed
    # the view's and viser's threads (new ones count from zero): the streaming cost itself
    view_threads_cpu = sum(v - threads0.get(k, 0.0) for k, v in threads1.items()) / elapsed
    end_ns, dev_end_ns = time.monotonic_ns(), rig.clock.now_ns()
    produced = {
        k: (d.sample_count - produced0[k]) / elapsed for k, d in (("camera", rig.camera), ("tactile", rig.tactile)) if d
    }
    load1 = os.getloadavg()[0]
    host = host_cpu_shares(host0, psutil.cpu_times())
    feats_frames = {k: (v - feats[k]) / elapsed for k, v in _feats_counts(view, recording).items()}
    return _Window(
        elapsed_s=elapsed,
        start_ns=start_ns,
        end_ns=end_ns,
        dev_start_ns=dev_start_ns,
        dev_end_ns=dev_end_ns,
        view_cpu=view_cpu,
        view_threads_cpu=view_threads_cpu,
        recorder_cpu=recorder_cpu if recording is not None else None,
        by_name=by_name,
        produced=produced,
        load0=load0,
        load1=load1,
        host=host,
        feats_frames=feats_frames,
        feats_skipped=view.feats_skipped - skipped0,
    )


def _stream_delivery(
    name: str, demo: ExpertDemo, view: LiveView, arrivals: list[tuple[int, int]], window: _Window
) -> dict[str, Any]:
    """How image stream ``name`` reached the client over the window (:func:`delivery_in_window`, plus the
    plain counts of what arrived)."""
    rig = demo.rig
    device = rig.camera if name == "wrist" else rig.tactile
    assert device is not None
    period_ns = round(1e9 / device.rate_hz)  # the simulated publisher's own period
    sends, unchanged = view.streams.recent(name)  # copied: the view is still streaming
    matching = match_arrivals(sends, arrivals)
    # the window's samples: captured from the start on, and a period before the end at the latest
    # (so the last one was certainly captured while the bench measured)
    samples = (window.dev_start_ns, window.dev_end_ns - period_ns)
    made = demo.published_ns_of(device.name)
    stream = delivery_in_window(
        matching, sends, period_ns, samples, demo.wall_ns_of, made, [dev for _t, dev in unchanged]
    )
    start_ns, end_ns, elapsed = window.start_ns, window.end_ns, window.elapsed_s
    got = [t for t, _key in arrivals if start_ns <= t <= end_ns]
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
    return stream


def _targets(streams: dict[str, Any]) -> tuple[dict[str, bool], dict[str, bool]]:
    """The targets checked on ``fps`` and latency, and the same read on what the client shows."""
    fps_ok = all(s["fps"] >= TARGET_FPS for s in streams.values())
    lat_ok = all(
        s["p95_latency_ms"] is not None and s["p95_latency_ms"] <= TARGET_P95_LATENCY_MS for s in streams.values()
    )
    # the same targets read on what the client shows: each sample's image sent, or equal to the one shown
    current_ok = all(s["current_fps"] >= TARGET_FPS for s in streams.values())
    sent_lat_ok = all(
        s["p95_latency_ms"] <= TARGET_P95_LATENCY_MS for s in streams.values() if s["p95_latency_ms"] is not None
    )
    return (
        {"fps>=25": fps_ok, "p95_latency_ms<=100": lat_ok},
        {"current_fps>=25": current_ok, "p95_latency_ms<=100 where sent": sent_lat_ok},
    )


def _report(
    args: argparse.Namespace, view_cfg: LiveViewConfig, demo: ExpertDemo, base_cpu: float, m: _Measurement
) -> dict[str, Any]:
    """The bench's JSON report of a measurement."""
    n_cpu = psutil.cpu_count() or 1
    w, streams = m.window, m.streams
    targets, targets_current = _targets(streams)
    load = (w.load0 + w.load1) / 2
    frames_per_s = sum(s["received_fps"] for s in streams.values())
    cost = w.view_cpu - base_cpu
    return {
        "bench": "stream",
        "seconds": args.seconds,
        "camera_resolution": [args.camera_width, args.camera_height],
        "force_source": m.force_source,
        "resend_unchanged": view_cfg.resend_unchanged,
        "flush_images": view_cfg.flush_images,
        "thread_nice": view_cfg.thread_nice,
        "feats_workers": view_cfg.feats_workers,
        "feats_max_wait_s": view_cfg.feats_max_wait_s,
        "feats_threads": view_cfg.feats_threads or default_threads(),
        "feats_device": m.feats_on,
        "streams": streams,
        "server_cpu_baseline_cores": base_cpu,
        "server_cpu_streaming_cores": w.view_cpu,
        "server_cpu_cost_cores": cost,
        # CPU of the view's own threads and viser's (encoding, websocket), measured per thread
        "view_threads_cpu_cores": w.view_threads_cpu,
        # CPU of the recorder's threads with --record (in server_cpu_cost_cores, not in the view's), else None
        "recorder_threads_cpu_cores": w.recorder_cpu,
        # every thread of the process while streaming (the simulation and the bench's client too), by name
        "thread_cpu_cores": w.by_name,
        "server_cpu_ms_per_frame": 1000.0 * w.view_threads_cpu / frames_per_s if frames_per_s > 0 else None,
        # frames per second one free core could stream at that cost (the load-independent figure)
        "frames_per_core_s": frames_per_s / w.view_threads_cpu if w.view_threads_cpu > 0 else None,
        "load_average_1min": load,
        # the whole machine's CPU time over the window: idle, and stolen by the hypervisor for other guests
        # (a shared host at a busy hour: the cores this process could not have had)
        "host_cpu_idle_fraction": w.host["idle"],
        "host_cpu_steal_fraction": w.host["steal"],
        # the share of a core a runnable thread gets on a machine this loaded (1.0 on an idle machine)
        "cpu_share_per_thread": n_cpu / max(load, float(n_cpu)),
        "task": args.task,
        "produced_fps": w.produced,
        # forward passes of the FEATS estimator per second, and frames whose estimate was shared (the live
        # view and the recorder read the same frames)
        "feats_frames_per_s": w.feats_frames,
        # tactile frames the view's estimator had no time for during the window (each costs a force image)
        "feats_skipped": w.feats_skipped,
        "recording": m.recorded,
        "sim_behind_realtime_s": demo.behind_s,
        "episodes": demo.episodes,
        "targets": targets,
        "targets_on_current_images": targets_current,
        "machine": f"{n_cpu} CPU, {round(psutil.virtual_memory().total / 2**30)} GiB",
    }
