"""``farm dataset``: build training datasets from raw episodes, export them to LeRobotDataset v3.0.

``farm dataset build --variant V --episodes DIR --out DIR [--json]`` synchronises every complete episode
under DIR to the tactile clock and writes ``OUT/dataset.zarr`` (see :mod:`farm_core.datasets.build`; the
action at step t is the synchronised state at step t+1). ``farm dataset export-lerobot --dataset DIR
--out DIR`` writes the LeRobotDataset v3.0 layout. ``farm dataset info --dataset DIR`` describes a store.
"""

from __future__ import annotations

import argparse
import shutil
from dataclasses import asdict, replace
from pathlib import Path
from typing import Any

from app.cli.arguments import int_at_least, positive_float
from app.cli.output import emit, progress
from app.jobs.events import EventWriter
from farm_core.datasets.build import BuildConfig, build_dataset
from farm_core.datasets.lerobot_export import ExportConfig, export_lerobot, verify_with_lerobot
from farm_core.datasets.schema import VARIANTS
from farm_core.datasets.store import open_dataset
from farm_core.datasets.sync import SyncConfig
from farm_core.errors import ConfigurationError


def register(sub: Any) -> None:
    parser = sub.add_parser("dataset", help="build datasets from episodes; export to LeRobot")
    dsub = parser.add_subparsers(dest="dataset_command", required=True, metavar="ACTION")

    b = dsub.add_parser("build", help="synchronise episodes and write a variant's zarr dataset")
    b.add_argument("--variant", required=True, choices=VARIANTS)
    b.add_argument("--episodes", required=True, type=Path, help="folder of recorded episodes (or one episode)")
    b.add_argument("--out", required=True, type=Path, help="dataset folder (gets dataset.zarr)")
    b.add_argument("--subsample", type=int_at_least(1), default=1, help="keep every n-th synchronised step")
    b.add_argument("--no-trim", action="store_true", help="keep idle starts and the tail after the last contact")
    b.add_argument("--force-source", choices=("auto", "feats", "gt"), default="auto")
    b.add_argument("--width-source", choices=("auto", "aruco", "gripper"), default="auto")
    b.add_argument("--gripper-closed-below-m", type=float, default=BuildConfig.gripper_closed_below_m)
    b.add_argument(
        "--image-size", type=int_at_least(8), default=BuildConfig.image_size, help="side (px) of the square images"
    )
    b.add_argument(
        "--camera-zoom",
        type=float,
        default=BuildConfig.camera_zoom,
        help="the wrist image shows the frame's central 1/ZOOM (1: the whole frame)",
    )
    b.add_argument("--include-incomplete", action="store_true", help="also use episodes cut short by a crash")
    b.add_argument("--overwrite", action="store_true", help="replace an existing dataset at --out")
    b.add_argument("--json", action="store_true", help="print one JSON object on standard output")
    b.set_defaults(handler=run_build)

    e = dsub.add_parser("export-lerobot", help="export a dataset to the LeRobotDataset v3.0 layout")
    e.add_argument("--dataset", required=True, type=Path)
    e.add_argument("--out", required=True, type=Path)
    e.add_argument("--fps", type=positive_float, default=None, help="frame rate (default 25 Hz / sync subsampling)")
    e.add_argument("--overwrite", action="store_true")
    e.add_argument("--verify-with", default=None, help="python of an environment with lerobot: load the export with it")
    e.add_argument("--json", action="store_true", help="print one JSON object on standard output")
    e.set_defaults(handler=run_export)

    i = dsub.add_parser("info", help="describe a dataset store")
    i.add_argument("--dataset", required=True, type=Path)
    i.add_argument("--json", action="store_true", help="print one JSON object on standard output")
    i.set_defaults(handler=run_info)


def run_build(args: argparse.Namespace) -> int:
    sync = replace(
        SyncConfig(),
        subsample=args.subsample,
        trim_idle=not args.no_trim,
        force_source=args.force_source,
        width_source=args.width_source,
    )
    cfg = BuildConfig(
        sync=sync,
        gripper_closed_below_m=args.gripper_closed_below_m,
        image_size=args.image_size,
        camera_zoom=args.camera_zoom,
        include_incomplete=args.include_incomplete,
        overwrite=args.overwrite,
    )
    events = EventWriter.from_env()
    result = build_dataset(
        args.variant,
        args.episodes,
        args.out,
        cfg,
        progress=progress,
        on_episode=lambda done, total: events.progress(done, total, "dataset build"),
    )
    emit(result.to_dict(), args.json)
    return 0


def run_export(args: argparse.Namespace) -> int:
    if args.verify_with and shutil.which(args.verify_with) is None:
        # before the export: with --overwrite it would already have replaced the old one
        raise ConfigurationError(
            f"--verify-with: '{args.verify_with}' is not a Python interpreter that can be run "
            "(make lerobot-env builds .venv-lerobot/bin/python)"
        )
    cfg = ExportConfig(fps=args.fps, overwrite=args.overwrite)
    progress(f"exporting {args.dataset} to LeRobotDataset v3.0 at {args.out}")
    result = export_lerobot(args.dataset, args.out, cfg)
    if args.verify_with:
        progress(f"loading the export with lerobot ({args.verify_with})")
        result["lerobot"] = verify_with_lerobot(args.out, args.verify_with)
    emit(result, args.json)
    return 0


def run_info(args: argparse.Namespace) -> int:
    ds = open_dataset(args.dataset)
    emit(
        {
            "path": str(ds.path),
            "variant": ds.variant,
            "task": ds.task,
            "n_episodes": ds.n_episodes,
            "n_steps": ds.n_steps,
            "episode_ends": ds.episode_ends.tolist(),
            "features": {k: v.to_dict() for k, v in ds.features.items()},
            "stats": {k: asdict(v) for k, v in ds.stats.items()},
            "sync": ds.sync,
        },
        args.json,
    )
    return 0
