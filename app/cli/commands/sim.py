"""``farm sim run``: roll out a scripted expert (or a checkpoint) on a simulated FARM task.

``farm sim run --task grape --policy expert --episodes 20 --seed 1000 --json`` prints one JSON object
``{"task", "policy", "episodes", "seed", "success_rate", "failures", "outcomes": [{"seed", "success",
"failure", "detail", "peak_force_n", "duration_s", "wall_s"}]}``. Episode ``i`` uses seed ``seed + i``.
``peak_force_n`` is the largest magnitude of the pad's total normal force (N, >= 0); ``duration_s`` is
simulated time. ``--render PATH`` (``.mp4`` or ``.gif``) writes the wrist and outside cameras side by side
for the first ``--render-episodes`` episodes.
"""

from __future__ import annotations

import argparse
import time
from collections import Counter
from pathlib import Path
from typing import Any

from app.cli.output import emit, progress
from farm_core.errors import ConfigurationError
from farm_core.eval.checkpoints import checkpoint_info
from farm_core.eval.demos import demo_context
from sim.evaluation import run_checkpoint_episode
from sim.experts.base import run_expert_episode
from sim.tasks.env import EnvConfig, TaskEnv
from sim.tasks.registry import EXPERT_POLICIES, TASK_NAMES, make_expert, make_task
from sim.tasks.video import EpisodeVideo


def register(sub: Any) -> None:
    parser = sub.add_parser("sim", help="the simulated FARM tasks")
    ssub = parser.add_subparsers(dest="sim_command", required=True, metavar="SIM_COMMAND")
    p = ssub.add_parser("run", help="roll out a policy on a simulated task; --json prints one JSON object")
    p.add_argument("--task", required=True, choices=TASK_NAMES)
    p.add_argument(
        "--policy",
        default="expert",
        help="'expert' (scripted, force by feel), 'expert-binary' (same motion, gripper fully open/closed) "
        "or a checkpoint folder",
    )
    p.add_argument("--episodes", type=int, default=1)
    p.add_argument("--seed", type=int, default=0, help="seed of the first episode (episode i uses seed + i)")
    p.add_argument("--render", type=Path, default=None, help="write a video (.mp4 or .gif) of the rollouts")
    p.add_argument("--render-episodes", type=int, default=1, help="how many episodes go into the video")
    p.add_argument("--render-size", type=int, nargs=2, default=(320, 240), metavar=("W", "H"))
    p.add_argument("--json", action="store_true", help="print one JSON object on standard output")
    p.set_defaults(handler=run_command)


def _check_checkpoint(path: str) -> None:
    """A clear error for a ``--policy`` that is neither an expert nor a checkpoint folder."""
    if not Path(path).exists():
        raise ConfigurationError(
            f"--policy {path}: not 'expert', 'expert-binary' or an existing checkpoint folder "
            "(train one with 'farm train')"
        )


def _env_config(policy: str, is_expert: bool) -> EnvConfig:
    """Experts need no rendered observations; a checkpoint gets them, stepped at its training rate."""
    if is_expert:
        return EnvConfig(render_images=False, tactile_grid=False)
    info = checkpoint_info(policy)
    return EnvConfig(control_period_s=float(demo_context(info.dataset, info.demonstrations).dt_s))


def run_command(args: argparse.Namespace) -> int:
    result = run(args)
    emit(result, args.json)
    return 0


def run(args: argparse.Namespace) -> dict[str, Any]:
    """Roll out ``args.episodes`` episodes and summarise them (see the module docstring)."""
    if args.episodes < 1:
        raise ConfigurationError("--episodes must be >= 1")
    is_expert = args.policy in EXPERT_POLICIES
    if not is_expert:
        _check_checkpoint(args.policy)
    env = TaskEnv(make_task(args.task), _env_config(args.policy, is_expert))
    video = EpisodeVideo(args.render, tuple(args.render_size)) if args.render is not None else None
    outcomes: list[dict[str, Any]] = []
    try:
        for i in range(args.episodes):
            seed = args.seed + i
            t0 = time.perf_counter()
            cb = None
            if video is not None and i < args.render_episodes:
                expert_ref: dict[str, Any] = {}

                def cb(e: TaskEnv, obs: dict[str, Any], _ref: dict[str, Any] = expert_ref, _seed: int = seed) -> None:
                    phase = getattr(_ref.get("expert"), "phase", "")
                    video.add(e, obs, f"seed {_seed}  {args.policy}  {phase}")

            if is_expert:
                expert = make_expert(args.task, binary=args.policy == "expert-binary")
                if cb is not None:
                    expert_ref["expert"] = expert
                info = run_expert_episode(env, expert, seed, cb)
            else:
                info = dict(run_checkpoint_episode(env, args.policy, seed))
                info.setdefault("duration_s", float(info.get("time_s", 0.0)))
            wall = time.perf_counter() - t0
            if video is not None and i < args.render_episodes:
                verdict = "SUCCESS" if info.get("success") else f"FAILED: {info.get('failure')}"
                last = env.observation()
                for _ in range(12):  # hold the verdict on screen for about half a second
                    video.add(env, last, f"seed {seed}  {verdict}  {info.get('detail', '')}", force=True)
            outcome = {
                "seed": seed,
                "success": bool(info.get("success")),
                "failure": info.get("failure"),
                "detail": info.get("detail", ""),
                "peak_force_n": round(float(info.get("peak_force_n", 0.0)), 4),
                "duration_s": round(float(info.get("duration_s", 0.0)), 3),
                "wall_s": round(wall, 3),
            }
            outcomes.append(outcome)
            progress(
                f"{args.task} {args.policy} seed {seed}: "
                f"{'success' if outcome['success'] else outcome['failure']} "
                f"(peak {outcome['peak_force_n']:.2f} N, {outcome['duration_s']:.1f} s sim, {wall:.1f} s wall)"
            )
    finally:
        env.close()
    result: dict[str, Any] = {
        "task": args.task,
        "policy": args.policy,
        "episodes": args.episodes,
        "seed": args.seed,
        "success_rate": sum(o["success"] for o in outcomes) / len(outcomes),
        "failures": dict(Counter(o["failure"] for o in outcomes if not o["success"])),
        "outcomes": outcomes,
    }
    if video is not None:
        result["video"] = str(video.write())
    return result
