"""``farm train``: train a FARM policy variant on a dataset built by ``farm dataset build``.

The same command runs data-parallel under ``torchrun --nproc-per-node N farm train ...`` (or
``python -m torch.distributed.run ... -m app.cli.main train ...``): gloo on the CPU, NCCL on GPUs, each
process at ``--batch-size`` (so N processes train at N x the batch), rank 0 alone writing the metrics,
checkpoints and summary and printing the result (see :mod:`farm_core.policy.distributed`).
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path
from typing import Any

from app.cli.arguments import int_at_least, positive_float, torch_device
from app.cli.output import emit
from app.jobs.events import EventWriter
from farm_core.datasets.schema import VARIANTS
from farm_core.errors import ConfigurationError
from farm_core.policy.config import PRESETS, policy_config_from_features, train_config_for_preset

log = logging.getLogger(__name__)


def register(sub: Any) -> None:
    p = sub.add_parser(
        "train",
        help="train a diffusion policy variant on a dataset (resumes from the latest checkpoint in --out)",
        description=(
            "Train the FARM diffusion policy or one of its baselines. Progress on standard error, metrics "
            "as JSON lines in OUT/metrics.jsonl, checkpoints (safetensors + JSON) in OUT/checkpoints. "
            "Under torchrun --nproc-per-node N it trains data-parallel: every process at --batch-size "
            "(N processes train at N x the batch); rank 0 writes the outputs."
        ),
    )
    p.add_argument("--variant", required=True, choices=VARIANTS, help="policy variant (must match the dataset)")
    p.add_argument("--dataset", required=True, type=Path, help="dataset folder (holds dataset.zarr)")
    p.add_argument("--out", required=True, type=Path, help="output folder (metrics, checkpoints)")
    p.add_argument("--preset", default="smoke", choices=PRESETS, help="smoke: tiny network; paper: the paper's")
    p.add_argument(
        "--steps",
        type=int_at_least(1),
        default=None,
        help="optimisation steps (preset default: smoke 300, paper 60000)",
    )
    p.add_argument(
        "--batch-size",
        type=int_at_least(1),
        default=None,
        help="batch size of each process (preset default: smoke 16, paper 64); under torchrun the run's batch is "
        "N x this",
    )
    p.add_argument("--lr", type=positive_float, default=None, help="peak learning rate (preset default)")
    p.add_argument("--save-every", type=int_at_least(1), default=None, help="checkpoint every N steps (preset default)")
    p.add_argument("--log-every", type=int_at_least(1), default=None, help="metrics record every N steps (preset)")
    p.add_argument(
        "--set",
        dest="overrides",
        action="append",
        type=policy_override,
        default=[],
        metavar="FIELD=VALUE",
        help="override a field of the preset's policy configuration (a JSON value: --set prediction_type=sample "
        "--set down_dims=[64,128,256]); repeatable",
    )
    p.add_argument("--seed", type=int, default=None, help="random seed (default 0)")
    p.add_argument(
        "--val-episodes",
        type=int_at_least(0),
        default=None,
        help="hold the dataset's last N episodes out and log the chunk error on them (preset default: cpu 2)",
    )
    p.add_argument("--workers", type=int_at_least(0), default=None, help="data-loader worker processes (default 0)")
    p.add_argument("--mixed-precision", choices=("no", "bf16"), default=None, help="bf16 autocast (default: no)")
    p.add_argument(
        "--device",
        type=torch_device,
        default=None,
        help="torch device (default: cuda when present, else cpu; under torchrun cuda means GPU LOCAL_RANK)",
    )
    p.add_argument(
        "--no-resume",
        action="store_true",
        help="start from scratch in --out (an earlier run there moves to OUT/previous-runs/)",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--json", action="store_true", help="print one JSON object on standard output")
    p.set_defaults(handler=run)


def policy_override(text: str) -> tuple[str, Any]:
    """``--set FIELD=VALUE``: the value as JSON (numbers, lists, true/false), else as a string."""
    field, sep, value = text.partition("=")
    if not sep or not field.strip():
        raise argparse.ArgumentTypeError(f"expected FIELD=VALUE, not {text!r}")
    try:
        parsed: Any = json.loads(value)
    except ValueError:
        parsed = value
    return field.strip(), parsed


def _open_dataset(path: Path, n_obs_steps: int, horizon: int, val_episodes: int) -> tuple[Any, Any]:
    from farm_core.datasets.training import split_windows

    return split_windows(path, n_obs_steps, horizon, val_episodes)


def run(args: argparse.Namespace) -> int:
    from farm_core.policy.distributed import shutdown

    try:
        return _train(args)
    finally:
        shutdown()  # leaves the process group of a torchrun run (nothing to do alone)


def _train(args: argparse.Namespace) -> int:
    """Train as ``args`` say; in a torchrun run only rank 0 reports and writes the summary."""
    from farm_core.datasets.store import open_dataset
    from farm_core.policy.distributed import context_from_env
    from farm_core.policy.train import RESULT_NAME, Trainer

    if args.device is not None and args.device.startswith("cuda"):
        import torch

        if not torch.cuda.is_available():  # before the output folder is made
            raise ConfigurationError(f"--device {args.device}: torch sees no CUDA GPU here; use cpu")
    ctx = context_from_env()
    store = open_dataset(args.dataset)
    if store.variant != args.variant:
        raise ConfigurationError(
            f"dataset {args.dataset} is a '{store.variant}' dataset, not '{args.variant}': "
            f"pass --variant {store.variant} or build a {args.variant} dataset"
        )
    pcfg = policy_config_from_features(args.variant, store.features, args.preset, **dict(args.overrides))
    tcfg = train_config_for_preset(
        args.preset,
        steps=args.steps,
        batch_size=args.batch_size,
        lr=args.lr,
        save_every=args.save_every,
        log_every=args.log_every,
        seed=args.seed,
        num_workers=args.workers,
        mixed_precision=args.mixed_precision,
        val_episodes=args.val_episodes,
    )
    dataset, val = _open_dataset(args.dataset, pcfg.n_obs_steps, pcfg.horizon, tcfg.val_episodes)
    trainer = Trainer(
        pcfg,
        tcfg,
        dataset,
        args.out,
        device=args.device,
        resume=not args.no_resume,
        dataset_path=str(Path(args.dataset).resolve()),
        distributed=ctx,
        val_dataset=val,
    )
    if ctx.is_main and trainer.resumed_from is not None:
        sys.stderr.write(f"resuming from {trainer.resumed_from} (step {trainer.step})\n")
    if trainer.archived_to is not None:
        sys.stderr.write(f"starting over: the earlier run's checkpoints and metrics are now in {trainer.archived_to}\n")
    if ctx.is_main and ctx.enabled:
        sys.stderr.write(
            f"data-parallel: {ctx.world_size} processes at batch {tcfg.batch_size} "
            f"(global batch {ctx.world_size * tcfg.batch_size}) on {trainer.device.type}\n"
        )
    events = EventWriter.from_env()
    events.enabled = events.enabled and ctx.is_main
    total = tcfg.steps

    def on_metrics(record: dict[str, Any]) -> None:
        step = int(record["step"])
        events.progress(step, total, "train")
        events.metric(step, record)

    result = trainer.run(
        progress=not args.no_progress,
        on_metrics=on_metrics,
        on_checkpoint=lambda step, path: events.checkpoint(step, path),
    )
    if not ctx.is_main:
        return 0
    out = {"variant": args.variant, "preset": args.preset, "dataset": str(args.dataset), **result.to_dict()}
    out["resumed_from"] = str(trainer.resumed_from) if trainer.resumed_from else None
    out["earlier_run_moved_to"] = str(trainer.archived_to) if trainer.archived_to else None
    out["batch_size"] = tcfg.batch_size
    out["global_batch_size"] = tcfg.batch_size * ctx.world_size
    (Path(args.out) / RESULT_NAME).write_text(json.dumps(out, indent=2))
    emit(out, args.json)
    return 0
