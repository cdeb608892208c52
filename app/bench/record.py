"""record: the simulated rig recorded in real time at its native rates; dropped frames per stream and save time.

The simulated rig runs its real-time thread (wrist camera 848x480 at 30 Hz, tactile 25 Hz with its
renderer, pose 120 Hz, gripper 50 Hz, arm 100 Hz); the recorder runs in thread mode exactly as on the real
rig, with the ArUco width (and FEATS force when its weights exist) computed while recording. Targets:
``dropped_frames`` = 0 for every stream, ``save_ms`` <= 500.
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
import time
from pathlib import Path
from typing import Any

from app.cli.output import progress
from farm_core.recording import Recorder, RecorderConfig, read_episode
from farm_core.rig import RigConfig, build_rig
from sim.recording import derived_streams
from sim.rig import sim_world

TARGET_SAVE_MS = 500.0


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--seconds", type=float, default=60.0, help="recording length (s)")
    parser.add_argument("--source", choices=("tap", "read"), default="tap", help="how samples are taken")
    parser.add_argument("--no-force", action="store_true", help="skip the FEATS estimator")
    parser.add_argument("--no-width", action="store_true", help="skip the ArUco width")
    parser.add_argument("--out", type=Path, default=None, help="keep the episode here (default: temporary)")


def run(args: argparse.Namespace) -> dict[str, Any]:
    rig = build_rig(RigConfig(name="sim", kind="sim", sim={"realtime": True}))
    world = sim_world(rig)
    missing: list[str] = []
    derived = derived_streams(rig, args.no_force, args.no_width, missing)
    root = args.out or Path(tempfile.mkdtemp(prefix="farm-bench-record-"))
    rig.connect()  # starts the world's real-time thread
    try:
        rec = Recorder(
            rig,
            root,
            RecorderConfig(required=("camera", "tactile", "pose", "gripper"), source=args.source),
            derived=derived,
        )
        overruns0 = world.realtime_overruns
        progress(f"recording the simulated rig in real time for {args.seconds:.0f} s ...")
        meta0 = rec.start(task="bench", operator="bench")
        wall0 = time.perf_counter()
        time.sleep(args.seconds)
        t0 = time.perf_counter()
        meta = rec.save()
        save_ms = (time.perf_counter() - t0) * 1e3
        wall_s = time.perf_counter() - wall0
        overruns = world.realtime_overruns - overruns0
        rec.stop()
    finally:
        rig.disconnect()
        world.close()
    folder = root / meta0.episode_id
    mcap_bytes = (folder / "episode.mcap").stat().st_size
    t_read = time.perf_counter()
    ep = read_episode(folder)
    read_s = time.perf_counter() - t_read
    streams: dict[str, dict[str, Any]] = {
        name: {
            "count": st.count,
            "rate_hz": round(st.rate_hz, 3),
            "nominal_rate_hz": st.nominal_rate_hz,
            "dropped_frames": st.dropped_frames,
            "overflow": st.overflow,
            "largest_gap_ms": round(st.largest_gap_ms, 3),
        }
        for name, st in meta.streams.items()
    }
    dropped = {name: st.dropped_frames for name, st in meta.streams.items()}
    result = {
        "seconds": args.seconds,
        "wall_s": round(wall_s, 3),
        "sim_duration_s": round(meta.duration_s, 3),
        "source": args.source,
        "streams": streams,
        "dropped_frames": dropped,
        "dropped_total": sum(dropped.values()),
        "save_ms": round(save_ms, 2),
        "mcap_mb": round(mcap_bytes / 1e6, 2),
        "read_back_s": round(read_s, 3),
        "read_back_counts": {t: len(s) for t, s in ep.streams.items()},
        "sim_realtime_overruns": overruns,
        "missing": missing,
        "targets": {"dropped_frames": 0, "save_ms": TARGET_SAVE_MS},
        "pass": sum(dropped.values()) == 0 and save_ms <= TARGET_SAVE_MS,
    }
    if args.out is None:
        shutil.rmtree(root, ignore_errors=True)
    return result
