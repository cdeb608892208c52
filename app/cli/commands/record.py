"""``farm record``: record demonstrations into raw episodes (MCAP + episode.json).

``--rig sim --operator expert`` records scripted expert demonstrations on the simulated rig: the task's
world carries the hand-held recording rig (wrist camera, GelSight twin with its tactile renderer, pose
tracker, gripper motor state), the recorder takes every sample after every physics step (nothing is
missed, however fast the simulation runs), FEATS force is estimated from the tactile frames and the grip
width is measured from the finger ArUco markers, both while recording. The expert's commanded action is
recorded on ``/targets/expert``. Other operators record for ``--seconds`` per episode in real time.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Any

from app.cli.arguments import int_at_least, positive_float
from app.cli.output import emit, progress
from app.services.default_adapters import person_derived_streams
from farm_core.errors import ConfigurationError
from farm_core.recording import Recorder, RecorderConfig, scan_episodes
from farm_core.recording.summary import episode_summary
from farm_core.rig import Rig, build_rig, load_rig_config
from sim.recording import ExpertDemoPlan, record_expert_demos, sim_rig_settings
from sim.rig import SimRig
from sim.tasks.registry import TASK_NAMES


def register(sub: Any) -> None:
    p = sub.add_parser("record", help="record demonstrations into raw episodes (MCAP + episode.json)")
    p.add_argument("--rig", default="sim", help="'sim' or a rig TOML file")
    p.add_argument("--task", required=True, help=f"task name ({', '.join(TASK_NAMES)})")
    p.add_argument("--episodes", type=int_at_least(1), default=1, help="number of episodes to keep")
    p.add_argument("--operator", default="expert", help="'expert' (scripted, simulation) or a person's name")
    p.add_argument("--out", required=True, type=Path, help="folder of episodes (created)")
    p.add_argument("--seed", type=int, default=0, help="first task seed (simulation)")
    p.add_argument("--seconds", type=positive_float, default=20.0, help="episode length for non-expert operators (s)")
    p.add_argument("--keep-failed", action="store_true", help="keep expert episodes that fail the task")
    p.add_argument(
        "--max-seconds", type=positive_float, default=None, help="cut expert episodes after this much simulated time"
    )
    p.add_argument(
        "--max-attempts", type=int_at_least(1), default=None, help="expert attempts (default 2 x episodes + 2)"
    )
    p.add_argument("--no-force", action="store_true", help="do not run the FEATS estimator while recording")
    p.add_argument("--no-width", action="store_true", help="do not measure the ArUco width while recording")
    p.add_argument("--json", action="store_true", help="print one JSON object on standard output")
    p.set_defaults(handler=run)


def record_expert(args: argparse.Namespace) -> dict[str, Any]:
    """``--operator expert``: scripted expert demonstrations on the simulated rig (:mod:`sim.recording`)."""
    rig_name, settings = sim_rig_settings(args.rig)
    plan = ExpertDemoPlan(
        task=args.task,
        episodes=args.episodes,
        seed=args.seed,
        operator=args.operator,
        keep_failed=args.keep_failed,
        max_seconds=args.max_seconds,
        max_attempts=args.max_attempts,
        force=not args.no_force,
        width=not args.no_width,
    )
    return record_expert_demos(plan, args.out, settings, rig_name=rig_name, progress=progress)


def record_timed(args: argparse.Namespace) -> dict[str, Any]:
    """Real-time recording of ``--episodes`` episodes of ``--seconds`` each on any rig (an emulated rig's
    emulators run while it records)."""
    cfg = load_rig_config(args.rig)
    if cfg.emulators is not None:
        from app.config import Settings
        from app.services.emulated_rig import start_emulated_hardware

        hardware = start_emulated_hardware(cfg, Settings().resolved_data_dir(), progress)
        try:
            return _record_on(build_rig(hardware.rig_config()), args)
        finally:
            hardware.stop()
    return _record_on(build_rig(cfg), args)


def _record_on(rig: Rig, args: argparse.Namespace) -> dict[str, Any]:
    rig.connect()
    world = rig.world if isinstance(rig, SimRig) else None
    started_rt = False
    if world is not None and not world.realtime:
        world.start_realtime()
        started_rt = True
    kept: list[dict[str, Any]] = []
    derived = [] if args.no_force else person_derived_streams(rig)  # FEATS force on a hardware rig
    rec = Recorder(rig, args.out, RecorderConfig(), derived=derived)
    try:
        for i in range(args.episodes):
            progress(f"episode {i + 1}/{args.episodes}: recording {args.seconds:.1f} s")
            rec.start(task=args.task, operator=args.operator)
            time.sleep(args.seconds)
            s0 = time.perf_counter()
            meta = rec.save()
            kept.append(episode_summary(meta, (time.perf_counter() - s0) * 1e3))
    finally:
        if rec.recording:
            rec.save()
        rec.stop()
        if started_rt and world is not None:
            world.stop_realtime()
        rig.disconnect()
    return {
        "out": str(args.out),
        "rig": rig.name,
        "task": args.task,
        "operator": args.operator,
        "n_episodes": len(kept),
        "episodes": kept,
        "missing": [],
    }


def run(args: argparse.Namespace) -> int:
    if args.task not in TASK_NAMES:
        raise ConfigurationError(f"unknown task '{args.task}' (expected one of {', '.join(TASK_NAMES)})")
    if not args.no_force:
        from farm_core.force.estimator import feats_device

        feats_device()  # a FARM_FEATS_DEVICE torch cannot use stops here, not as episodes without FEATS force
    # episodes a crash left behind in --out are marked incomplete (their files are not touched)
    interrupted = (
        [m.episode_id for m in scan_episodes(args.out) if m.status == "incomplete"] if args.out.is_dir() else []
    )
    result = record_expert(args) if args.operator == "expert" else record_timed(args)
    result["incomplete_in_out"] = interrupted
    emit(result, args.json)
    return 0 if result["n_episodes"] >= min(args.episodes, 1) else 1
