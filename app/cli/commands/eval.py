"""``farm eval``: roll a policy checkpoint out on a simulated task and report success rate and force matching.

``farm eval --checkpoint DIR --task T --rollouts N --seed S [--out DIR] [--demos DIR] [--json]`` loads the
checkpoint (a checkpoint folder, a ``farm train`` output folder, or ``shipped:NAME``: a policy shipped with
the package, :mod:`farm_core.policy.shipped`), runs N rollouts (seeds S..S+N-1) on the
MuJoCo task faster than real time — one action per dataset step, the variant's gripper scheme (dual-mode
for farm and force-aware, width-only for tactile-aware, binary for vision-only) on the simulated XL430, the
task's automatic success detection — and prints ``success_rate``, ``ci95`` (95 % Wilson), ``w1_n``
(equal-mass Wasserstein-1 between the demonstrations' and the rollouts' normal forces, N; null with a
``w1_reason`` when there are no demonstrations) and per-rollout ``outcomes``. The demonstrations are the
dataset the checkpoint was trained on (named in its config) or ``--demos`` (a dataset or a folder of
recorded episodes). With ``--out`` it writes per-rollout traces (JSON, CSV, PNG), ``force_ecdf.png``,
``summary.json`` and ``evaluation.json``.

Two ways to step: ``--mode env`` (default) executes one action per ``TaskEnv.step`` (the environment's
gripper controller in the variant's scheme; inference pauses the simulation); ``--mode runner`` runs
:class:`farm_core.control.runner.PolicyRunner` in stepped mode on the simulated arm, gripper and GelSight
twin (the runner's own dual-mode/width/binary controller on every tactile frame, safety limits, chunks
released ``--latency`` s after their observation with stale actions dropped).

The library path is :func:`sim.evaluation.evaluate_checkpoint` (``farm reproduce`` calls it too).
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from app.cli.arguments import int_at_least, non_negative_float, positive_float, torch_device
from app.cli.output import emit, progress
from app.jobs.events import EventWriter
from farm_core.errors import ConfigurationError
from farm_core.eval.records import RolloutRecord
from sim.evaluation import MODES, evaluate_checkpoint
from sim.tasks.registry import TASK_NAMES


def latency_arg(text: str) -> float | None:
    """``--latency``: seconds (>= 0), or ``measured`` (None)."""
    return None if text.strip().lower() == "measured" else non_negative_float(text)


def register(sub: Any) -> None:
    p = sub.add_parser("eval", help="evaluate a policy checkpoint on a simulated task")
    p.add_argument(
        "--checkpoint",
        required=True,
        type=Path,
        help="checkpoint folder, `farm train` output folder, or shipped:NAME (a policy shipped with the package)",
    )
    p.add_argument("--task", required=True, choices=TASK_NAMES)
    p.add_argument("--rollouts", type=int_at_least(1), default=20, help="number of rollouts")
    p.add_argument("--seed", type=int, default=0, help="seed of the first rollout (then +1 each)")
    p.add_argument("--out", type=Path, default=None, help="folder for traces, plots and summary.json")
    p.add_argument("--demos", type=Path, default=None, help="demonstrations when the checkpoint names no dataset")
    p.add_argument(
        "--max-seconds", type=positive_float, default=None, help="cut rollouts after this much simulated time"
    )
    p.add_argument(
        "--device", type=torch_device, default=None, help="torch device for the policy (default: cuda if available)"
    )
    p.add_argument("--force-source", choices=("gt", "feats"), default=None, help="override the dataset's force source")
    p.add_argument("--width-source", choices=("aruco", "gripper"), default=None, help="override the width source")
    p.add_argument(
        "--mode",
        choices=MODES,
        default="env",
        help="env: one action per task-environment step; runner: the policy runner in stepped mode",
    )
    p.add_argument(
        "--latency",
        type=latency_arg,
        default=0.0,
        help="runner mode: inference latency (s), or 'measured': the policy's own chunk time on this machine",
    )
    p.add_argument("--threads", type=int_at_least(1), default=None, help="torch CPU threads (default: torch's own)")
    p.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    p.add_argument("--json", action="store_true", help="print one JSON object on standard output")
    p.set_defaults(handler=run)


#: files in an ``--out`` folder that say it holds an earlier evaluation, which ``farm eval`` does not overwrite
EVALUATION_FILES = ("summary.json", "evaluation.json")


def run(args: argparse.Namespace) -> int:
    if args.out is not None:
        earlier = [n for n in EVALUATION_FILES if (Path(args.out) / n).exists()]
        if earlier:
            raise ConfigurationError(
                f"--out {args.out} holds an earlier evaluation ({', '.join(earlier)}): "
                "choose another --out, or move that one away first"
            )
    if args.threads is not None:
        import torch

        torch.set_num_threads(max(1, args.threads))

    events = EventWriter.from_env()

    def show(rec: RolloutRecord) -> None:
        outcome = "success" if rec.success else f"failure ({rec.failure})"
        progress(
            f"rollout {rec.index + 1}/{args.rollouts} seed {rec.seed}: {outcome}, {rec.steps} steps, "
            f"{rec.duration_s:.1f} s sim in {rec.wall_s:.1f} s, peak {rec.peak_force_n:.2f} N"
        )
        events.progress(min(rec.index + 1, args.rollouts), args.rollouts, f"rollout {rec.index + 1}: {outcome}")

    result = evaluate_checkpoint(
        args.checkpoint,
        args.task,
        args.rollouts,
        args.seed,
        out=args.out,
        demos=args.demos,
        max_duration_s=args.max_seconds,
        device=args.device,
        force_source=args.force_source,
        width_source=args.width_source,
        plots=not args.no_plots,
        on_rollout=show,
        mode=args.mode,
        latency_s=args.latency,
    )
    emit(result.to_dict(), args.json)
    return 0
