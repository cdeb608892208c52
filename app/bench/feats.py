"""FEATS force estimation speed: ms per frame (batch 1) per backend, estimator alone and frame -> totals.

For every backend of :class:`farm_core.force.estimator.ForceEstimator` it reports the median time of the
network alone (from the input stage's uint8 output to the normalised grids, as the estimator runs it) and
of the whole path from a 240x320 uint8 frame to the totals (input stage, tensor conversion, network,
un-normalisation, the marker-dot shear when the weights have one, sums; ``ms_per_frame_marker_shear``
times that shear alone, per frame over all the checked frames), and how far its grids are from the
reference computation (the whole network in eager fp32; behind the cell-aligned input stage the backends
run it windowed) on real and simulated frames (``max_rel_dev``: the largest cell deviation over the largest
reference cell magnitude, per frame, maximised over frames). On CUDA (when present) the same is measured
on the GPU.

The target was set on another machine, against its timings of the whole network in PyTorch (eager fp32
about 23 ms, channels_last about 14.5 ms): ``issue_reference`` times those same two computations here, in
this run, and ``machine_factor`` (channels_last here over 14.5 ms) says how much slower this machine is, so
``ms_per_frame`` can be read against ``target_ms`` and against ``target_ms_at_machine_factor``.
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch

from farm_core.force.estimator import BACKENDS, DEFAULT_BACKEND, SIM_WEIGHTS, ForceEstimator
from farm_core.force.preprocess import feats_crop

TOLERANCE = 0.01  # outputs must stay within 1% of the eager fp32 reference
TARGET_MS = 10.0
#: the issue's timings of the whole network in PyTorch on the machine the target was set on (batch 1, 2 threads)
ISSUE_REFERENCE_MS = {"eager": 23.0, "channels_last": 14.5}
FIXTURE_NAMES = ("cuboid_10-2-284.png", "nocontact_rgb.png")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--threads", type=int, default=2, help="torch CPU threads")
    parser.add_argument("--iters", type=int, default=30, help="timed iterations per measurement")
    parser.add_argument("--warmup", type=int, default=5)
    parser.add_argument("--weights", default=str(SIM_WEIGHTS))
    parser.add_argument(
        "--backends",
        default=",".join(b for b in BACKENDS if b != "compile"),
        help=f"comma-separated subset of {','.join(BACKENDS)} (compile takes a minute to start)",
    )
    parser.add_argument("--fixtures", default=None, help="folder with real GelSight frames for the deviation check")


def _frames(fixtures: str | None) -> list[np.ndarray]:
    frames: list[np.ndarray] = []
    folder = Path(fixtures) if fixtures else Path(__file__).resolve().parents[2].parent / "shared/fixtures/gelsight"
    for name in FIXTURE_NAMES:
        bgr = cv2.imread(str(folder / name))
        if bgr is not None:
            frames.append(np.ascontiguousarray(bgr[..., ::-1]))
    try:
        from sim.tactile.dataset import TactileDataGenerator

        gen = TactileDataGenerator(seed=7)
        frames += [gen.sample().image for _ in range(6)]
    except ImportError:  # pragma: no cover - sim is part of this repository
        pass
    if not frames:
        frames = [np.full((240, 320, 3), 128, np.uint8)]
    return frames


def _time_ms(fn: Any, iters: int, warmup: int, sync: Any = None) -> float:
    for _ in range(warmup):
        fn()
    if sync:
        sync()
    times = []
    for _ in range(iters):
        t = time.perf_counter()
        fn()
        if sync:
            sync()
        times.append((time.perf_counter() - t) * 1e3)
    return statistics.median(times)


def _measure(
    est: ForceEstimator, frames: list[np.ndarray], ref: list[np.ndarray] | None, args: Any
) -> tuple[dict[str, Any], list[np.ndarray]]:
    dev = est.device
    sync = torch.cuda.synchronize if dev.type == "cuda" else None
    frame = frames[0]
    staged = est.staged([frame])  # what the network is fed: the input stage's output
    t_start = time.perf_counter()
    est.network_u8(staged)  # builds the backend (trace/compile)
    setup_s = time.perf_counter() - t_start
    # as estimate_batch runs it: uint8 in (OpenVINO scales it inside its graph), normalised grids out
    net_ms = _time_ms(lambda: est.network_u8(staged), args.iters, args.warmup, sync)
    path_ms = _time_ms(lambda: est.estimate(frame), args.iters, args.warmup, sync)
    raw = np.asarray(cv2.resize(frame, (640, 480)), dtype=np.uint8)
    raw_ms = _time_ms(lambda: est.estimate(feats_crop(raw)), max(5, args.iters // 3), 2, sync)
    grids = [est.estimate(f).grid_n for f in frames]
    out: dict[str, Any] = {
        "ms_per_frame_network": round(net_ms, 3),
        "ms_per_frame_frame_to_totals": round(path_ms, 3),
        "ms_per_frame_raw_frame_to_totals": round(raw_ms, 3),
        "setup_s": round(setup_s, 2),
        "windowed": est.net is not est.model,
    }
    if est.shear is not None:  # part of frame -> totals: the shear channels from the marker dots
        shear = est.shear

        def all_frames() -> None:
            for f, g in zip(frames, grids, strict=True):
                shear.grids(f, g[2])

        # over every checked frame in turn, real and simulated looks: the mean per frame
        out["ms_per_frame_marker_shear"] = round(_time_ms(all_frames, max(1, args.iters // 5), 1) / len(frames), 3)
    if ref is not None:
        rel = [float(np.abs(g - r).max() / max(np.abs(r).max(), 1e-6)) for g, r in zip(grids, ref, strict=True)]
        tot = [float(np.abs(g.sum(axis=(1, 2)) - r.sum(axis=(1, 2))).max()) for g, r in zip(grids, ref, strict=True)]
        out["max_rel_dev"] = round(max(rel), 6)
        out["max_total_dev_n"] = round(max(tot), 6)
        out["within_1pct"] = max(rel) <= TOLERANCE
    return out, grids


def _issue_reference(args: argparse.Namespace, frame: np.ndarray, eager: ForceEstimator) -> dict[str, Any]:
    """The issue's reference computations timed here: the whole network (not windowed) in PyTorch, eager
    fp32 (``eager``, the run's reference estimator) and channels_last, from the staged uint8 image to the
    normalised grids."""
    timed: dict[str, float] = {}
    for backend in ISSUE_REFERENCE_MS:
        est = eager if backend == "eager" else ForceEstimator.load(args.weights, backend=backend, windowed=False)
        staged = est.staged([frame])
        timed[backend] = round(_time_ms(lambda e=est, s=staged: e.network_u8(s), args.iters, args.warmup), 3)
    factor = timed["channels_last"] / ISSUE_REFERENCE_MS["channels_last"]
    return {
        "ms_here": timed,
        "ms_in_issue": dict(ISSUE_REFERENCE_MS),
        "machine_factor": round(factor, 3),
        "target_ms_at_machine_factor": round(TARGET_MS * factor, 2),
    }


def run(args: argparse.Namespace) -> dict[str, Any]:
    torch.set_num_threads(args.threads)
    frames = _frames(args.fixtures)
    backends = [b.strip() for b in args.backends.split(",") if b.strip()]
    # the reference computation: the whole FEATS network, eager fp32
    ref_est = ForceEstimator.load(args.weights, backend="eager", windowed=False)
    ref = [ref_est.estimate(f).grid_n for f in frames]
    cpu: dict[str, Any] = {}
    for b in backends:
        est = ForceEstimator.load(args.weights, backend=b, threads=args.threads)
        cpu[b], _ = _measure(est, frames, ref, args)
    if any(r.get("windowed") for r in cpu.values()) and DEFAULT_BACKEND in backends:
        # the same backend on the whole network, measured in this run: what the windowing saves here
        est = ForceEstimator.load(args.weights, backend=DEFAULT_BACKEND, threads=args.threads, windowed=False)
        whole, _ = _measure(est, frames, ref, args)
    else:
        whole = None
    ok = {b: r for b, r in cpu.items() if r.get("within_1pct")}
    best = min(ok, key=lambda b: ok[b]["ms_per_frame_network"]) if ok else None
    result: dict[str, Any] = {
        "threads": args.threads,
        "batch": 1,
        "frames_checked": len(frames),
        "default_backend": DEFAULT_BACKEND,
        "cpu": cpu,
        "fastest_within_1pct": best,
        "ms_per_frame": cpu[best]["ms_per_frame_network"] if best else None,
        "ms_per_frame_frame_to_totals": cpu[best]["ms_per_frame_frame_to_totals"] if best else None,
        "target_ms": TARGET_MS,
        "default_backend_whole_network": whole,
        "issue_reference": _issue_reference(args, frames[0], ref_est),
    }
    if torch.cuda.is_available():
        cuda: dict[str, Any] = {}
        for b in ("eager", "channels_last", "bf16"):
            est = ForceEstimator.load(args.weights, device="cuda", backend=b)
            cuda[b], _ = _measure(est, frames, ref, args)
        result["cuda"] = cuda
        result["cuda_device"] = torch.cuda.get_device_name(0)
    return result
