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
import importlib
import inspect
import logging
import pkgutil
import time
from pathlib import Path
from typing import Any

from app.cli.arguments import int_at_least, positive_float
from app.cli.output import emit, progress
from farm_core.errors import ConfigurationError, FarmError
from farm_core.recording import DerivedStream, EpisodeMeta, Recorder, RecorderConfig, scan_episodes
from farm_core.rig import Rig, build_rig, load_rig_config

log = logging.getLogger(__name__)

TASKS = ("plant", "grape", "screw")


def register(sub: Any) -> None:
    p = sub.add_parser("record", help="record demonstrations into raw episodes (MCAP + episode.json)")
    p.add_argument("--rig", default="sim", help="'sim' or a rig TOML file")
    p.add_argument("--task", required=True, help=f"task name ({', '.join(TASKS)})")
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


def _stream_summary(meta: EpisodeMeta) -> dict[str, Any]:
    return {
        name: {
            "count": st.count,
            "rate_hz": round(st.rate_hz, 3),
            "dropped_frames": st.dropped_frames,
            "largest_gap_ms": round(st.largest_gap_ms, 3),
        }
        for name, st in meta.streams.items()
    }


def _episode_summary(meta: EpisodeMeta, save_ms: float | None = None) -> dict[str, Any]:
    out: dict[str, Any] = {
        "episode_id": meta.episode_id,
        "status": meta.status,
        "duration_s": round(meta.duration_s, 3),
        "streams": _stream_summary(meta),
    }
    for key in ("success", "failure", "seed"):
        if key in meta.notes:
            out[key] = meta.notes[key]
    if save_ms is not None:
        out["save_ms"] = round(save_ms, 2)
    return out


# -- the simulated hand-held recording rig on a task world ------------------------------------------
def find_task_and_expert(task: str) -> tuple[Any, Any]:
    """The Task class (``sim.tasks.<task>``) and scripted Expert class (``sim.experts.<task>``) of ``task``."""
    try:
        from sim.experts.base import Expert
        from sim.tasks.base import Task
    except ImportError as err:
        raise ConfigurationError(f"the simulation tasks/experts are not available: {err}") from err

    def pick(module_name: str, base: type, attr: str) -> Any:
        try:
            module = importlib.import_module(module_name)
        except ModuleNotFoundError as err:
            if err.name == module_name:
                return None
            raise
        for _, obj in inspect.getmembers(module, inspect.isclass):
            if issubclass(obj, base) and obj is not base and getattr(obj, attr, None) == task:
                return obj
        return None

    task_cls = pick(f"sim.tasks.{task}", Task, "name")
    expert_cls = pick(f"sim.experts.{task}", Expert, "task_name")
    if task_cls is None or expert_cls is None:
        have = sorted(m.name for m in pkgutil.iter_modules(importlib.import_module("sim.experts").__path__))
        raise ConfigurationError(
            f"task '{task}': no {'task' if task_cls is None else 'scripted expert'} in the simulation yet "
            f"(experts available: {', '.join(h for h in have if h != 'base') or 'none'})"
        )
    return task_cls, expert_cls


def sim_recording_rig(env: Any, settings: Any) -> Rig:
    """The hand-held recording rig (camera, tactile, pose, gripper) on ``env.world`` (devices connected)."""
    from sim.devices import SimCamera, SimPose, SimTactile
    from sim.rig import default_tactile_renderer

    world = env.world
    renderer = default_tactile_renderer() if settings.tactile_renderer else None
    rig = Rig(
        name="sim",
        clock=world,
        camera=SimCamera("sim.camera", world, settings.camera_width, settings.camera_height, settings.camera_rate_hz),
        tactile=SimTactile("sim.tactile", world, renderer=renderer, rate_hz=settings.tactile_rate_hz),
        pose=SimPose("sim.pose", world, rate_hz=settings.pose_rate_hz, noise_std_m=settings.pose_noise_std_m),
        gripper=env.gripper,
        is_sim=True,
        extras={"world": world},
    )
    rig.connect()
    return rig


def derived_streams(rig: Rig, no_force: bool, no_width: bool, missing: list[str]) -> list[DerivedStream]:
    """FEATS force and ArUco width streams where available; what is not is appended to ``missing``."""
    from farm_core.recording.derived import aruco_width_stream, feats_force_stream

    out: list[DerivedStream] = []
    if not no_force:
        try:
            out.append(feats_force_stream(sensor=rig.tactile))
        except FarmError as err:
            missing.append(f"force: {err}")
    if not no_width and rig.camera is not None:
        try:
            from farm_core.calibration.aruco_width import ArucoWidthConfig, CameraIntrinsics

            world = rig.extras["world"]
            w, h = rig.camera.resolution
            mc = world.config.model
            cfg = ArucoWidthConfig(
                intrinsics=CameraIntrinsics(*world.camera_intrinsics(w, h)),
                marker_size_m=mc.marker_size_m,
                width_offset_m=2 * mc.marker_offset_m,
            )
            out.append(aruco_width_stream(cfg))
        except (ImportError, AttributeError, FarmError) as err:
            missing.append(f"width: {err}")
    return out


def record_expert(args: argparse.Namespace) -> dict[str, Any]:
    from sim.rig import parse_sim_settings
    from sim.tasks.env import EnvConfig, TaskEnv

    cfg = load_rig_config(args.rig)
    if cfg.kind != "sim":
        raise ConfigurationError("--operator expert needs the simulated rig (--rig sim or a kind = 'sim' rig file)")
    settings = parse_sim_settings(cfg.sim, cfg.name)
    task_cls, expert_cls = find_task_and_expert(args.task)
    env = TaskEnv(task_cls(), EnvConfig(render_images=False, tactile_grid=False))
    missing: list[str] = []
    rig = sim_recording_rig(env, settings)
    if rig.tactile is not None and getattr(rig.tactile, "renderer", None) is None:
        missing.append("tactile images: no tactile renderer (sim.tactile.render) — frames carry only the grid")
    derived = derived_streams(rig, args.no_force, args.no_width, missing)
    rec = Recorder(
        rig,
        args.out,
        RecorderConfig(required=("camera", "tactile", "pose"), record_arm=False),
        derived=derived,
        mode="pump",
    )
    world = env.world

    def pump(_: Any) -> None:
        rec.pump()

    hook = world.add_post_step_hook(pump)
    expert = expert_cls()
    kept: list[dict[str, Any]] = []
    discarded = 0
    attempts = args.max_attempts or (2 * args.episodes + 2)
    try:
        for attempt in range(attempts):
            if len(kept) >= args.episodes:
                break
            seed = args.seed + attempt
            obs, info = env.reset(seed=seed)
            expert.reset(env, obs)
            rec.start(task=args.task, operator=args.operator, notes={"seed": seed, "expert": expert.name})
            done = False
            t0 = time.perf_counter()
            t_start_s = world.time_s
            cut = False
            while not done:
                if args.max_seconds is not None and world.time_s - t_start_s >= args.max_seconds - 1e-9:
                    cut = True
                    break
                action = expert.act(obs, info)
                rec.log_values(
                    "expert",
                    world.now_ns(),
                    {"pose9": action[:9], "width_m": float(action[9]), "force_n": float(action[10])},
                )
                obs, _, terminated, truncated, info = env.step(action)
                done = terminated or truncated
            outcome = {
                "success": bool(info.get("success")) and not cut,
                "failure": "cut" if cut else info.get("failure"),
                "seed": seed,
            }
            if outcome["success"] or args.keep_failed:
                s0 = time.perf_counter()
                meta = rec.save(notes=outcome)
                save_ms = (time.perf_counter() - s0) * 1e3
                kept.append(_episode_summary(meta, save_ms))
                progress(
                    f"{meta.episode_id}: seed {seed} {'success' if outcome['success'] else outcome['failure']}, "
                    f"{meta.duration_s:.1f} s sim in {time.perf_counter() - t0:.1f} s, saved in {save_ms:.0f} ms"
                )
            else:
                rec.discard()
                discarded += 1
                progress(f"seed {seed}: expert failed ({outcome['failure']}); episode discarded")
    finally:
        if rec.recording:
            rec.discard()
        world.remove_hook(hook)
        rec.stop()
        for dev in (rig.camera, rig.tactile, rig.pose):
            if dev is not None:
                dev.disconnect()
        env.close()
    return {
        "out": str(args.out),
        "rig": cfg.name,
        "task": args.task,
        "operator": args.operator,
        "requested": args.episodes,
        "n_episodes": len(kept),
        "n_success": sum(1 for e in kept if e.get("success")),
        "discarded": discarded,
        "episodes": kept,
        "missing": missing,
    }


def record_timed(args: argparse.Namespace) -> dict[str, Any]:
    """Real-time recording of ``--episodes`` episodes of ``--seconds`` each on any rig."""
    rig = build_rig(args.rig)
    rig.connect()
    world = rig.extras.get("world")
    started_rt = False
    if world is not None and not world.realtime:
        world.start_realtime()
        started_rt = True
    kept: list[dict[str, Any]] = []
    rec = Recorder(rig, args.out, RecorderConfig())
    try:
        for i in range(args.episodes):
            progress(f"episode {i + 1}/{args.episodes}: recording {args.seconds:.1f} s")
            rec.start(task=args.task, operator=args.operator)
            time.sleep(args.seconds)
            s0 = time.perf_counter()
            meta = rec.save()
            kept.append(_episode_summary(meta, (time.perf_counter() - s0) * 1e3))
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
    if args.task not in TASKS:
        raise ConfigurationError(f"unknown task '{args.task}' (expected one of {', '.join(TASKS)})")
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
