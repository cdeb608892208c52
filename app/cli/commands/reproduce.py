"""``farm reproduce``: the paper's experiment in simulation, resumable.

``farm reproduce --profile smoke|paper --out DIR [--json]`` records expert demonstrations of every task
(plant, grape, screw), builds the four variant datasets per task, trains twelve policies, evaluates each
on its task, and writes ``results.json``, ``report.md`` (the paper's table with our numbers next to the
paper's) and ``plots/``. ``paper``: 30 demonstrations per task, the paper's network for 60,000 steps,
20 rollouts per policy (a GPU job). ``smoke``: two short demonstrations, a few training steps of the tiny
network, one short rollout — the plumbing in minutes on a CPU, numbers without meaning.

Every stage leaves a marker in ``DIR/stages/``; running the same command again skips finished stages, so
an interrupted run continues (``--restart`` discards a previous run in DIR). The stages are library calls:
recording through :func:`sim.recording.record_expert_demos`, :func:`farm_core.datasets.build.build_dataset`,
:class:`farm_core.policy.train.Trainer` and :func:`sim.evaluation.evaluate_checkpoint`
(:class:`sim.evaluation.SimBackend`).
See :mod:`farm_core.eval.experiment`.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

from app.cli.output import emit, progress
from farm_core.datasets.schema import VARIANTS
from farm_core.errors import ConfigurationError
from farm_core.eval.experiment import PROFILES, TASKS, StageStore, get_profile, reset_experiment, run_experiment
from sim.evaluation import SimBackend


def register(sub: Any) -> None:
    p = sub.add_parser("reproduce", help="run the paper's experiment in simulation (resumable)")
    p.add_argument("--profile", required=True, choices=tuple(PROFILES), help="smoke (CPU minutes) or paper (GPU)")
    p.add_argument("--out", required=True, type=Path, help="experiment folder (created; re-run to resume)")
    p.add_argument("--tasks", default=None, help=f"comma-separated subset of {','.join(TASKS)}")
    p.add_argument("--variants", default=None, help=f"comma-separated subset of {','.join(VARIANTS)}")
    p.add_argument("--restart", action="store_true", help="discard a previous run in --out and start over")
    p.add_argument(
        "--device", default=None, help="torch device for training and evaluation (default: cuda if available)"
    )
    p.add_argument(
        "--threads", type=int, default=None, help="torch CPU threads (default: 1 for smoke, torch's own for paper)"
    )
    p.add_argument(
        "--results",
        type=Path,
        default=None,
        help="publish each evaluated policy into this folder as it lands (e.g. results/sim-cpu) and skip the "
        "policies it already holds",
    )
    p.add_argument(
        "--readme", type=Path, default=None, help="with --results: rewrite the results table between its markers"
    )
    p.add_argument(
        "--ship",
        action="store_true",
        help="with --results: ship each task's FARM policy with the project (farm_core/policy/shipped/farm-TASK)",
    )
    p.add_argument("--json", action="store_true", help="print one JSON object on standard output")
    p.set_defaults(handler=run)


def _publisher(args: argparse.Namespace, profile: Any) -> tuple[Any, Callable[[str, str], None] | None]:
    """The results store of ``--results`` (None without it) and the stage hook that publishes into it."""
    if args.results is None:
        if args.readme is not None or args.ship:
            raise ConfigurationError("--readme and --ship need --results (they are written from the published results)")
        return None, None
    from farm_core.eval.publish import ResultsStore, publishing_hook

    if args.readme is not None and not args.readme.is_file():
        raise ConfigurationError(f"--readme {args.readme}: no such file")
    # the folder holds the whole profile's table, whichever subset (--tasks, --variants) this run does
    store = ResultsStore(args.results, get_profile(profile.name), " ".join(["farm", *sys.argv[1:]]))
    return store, publishing_hook(store, Path(args.out), args.readme, progress, ship=args.ship)


def run(args: argparse.Namespace) -> int:
    from farm_core.force.estimator import feats_device

    feats_device()  # a FARM_FEATS_DEVICE torch cannot use stops the run here, not as demos without FEATS force
    overrides: dict[str, Any] = {}
    if args.tasks:
        overrides["tasks"] = tuple(t.strip() for t in args.tasks.split(",") if t.strip())
    if args.variants:
        overrides["variants"] = tuple(v.strip() for v in args.variants.split(",") if v.strip())
    profile = get_profile(args.profile, **overrides)
    threads = args.threads if args.threads is not None else (1 if profile.train_preset == "smoke" else None)
    if threads is not None:
        import torch

        torch.set_num_threads(max(1, threads))
    store, on_stage = _publisher(args, profile)
    if args.restart:
        reset_experiment(args.out)
    if store is not None:
        stages = StageStore(Path(args.out), profile)
        stages.open()
        for name in store.mark_published(stages):
            progress(f"[reproduce] {name}: published in {args.results}, skipped")
    result = run_experiment(
        profile,
        args.out,
        SimBackend(args.device, progress=progress),
        device=args.device,
        progress=progress,
        on_stage=on_stage,
    )
    if store is not None:
        store.write_summary(args.readme)
    emit(result.to_dict(), args.json)
    return 0
