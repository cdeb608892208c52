"""``farm force``: FEATS force estimation from tactile images, and training the sim-trained estimator.

* ``farm force estimate --image PATH [--weights PATH --norm PATH] [--raw] [--out PNG] --json``: totals
  ``fx_n``, ``fy_n``, ``fz_n`` (N, normal negative when pressing) and a picture of the three force channels
  next to the input.
* ``farm force train --out DIR [--samples N --steps N --eval-samples N] --json``: generate simulated pairs
  (``sim.tactile.dataset``), train the FEATS network on them, write ``sim_feats.safetensors`` + JSON config,
  and report held-out errors. ``--init`` continues from given weights (the JSON keeps the chain);
  ``--channel-weights SX SY NZ`` and ``--total-weight`` weigh the loss's channels and totals. The shipped
  ``farm_core/force/weights/sim_feats.*`` and the commands that made them are in docs/force-estimator.md.
* ``farm force evaluate [--weights PATH --samples N --seed S --look randomised|nominal] --json``: held-out
  errors of weights on fresh simulated pairs, with the floor of the normal-force error that the generator's
  unseen stiffness and light gain set (:mod:`sim.tactile.force_floor`).
* ``farm force calibrate-shear --weights PATH [--samples N --seed S] --json``: fit the gain of the
  marker-motion shear (:mod:`farm_core.force.marker_shear`) of weights whose input stage hides the marker
  dots, on simulated presses with the simulated sensor's dot pattern as reference; store it in the weights'
  JSON and report the held-out errors with it. ``farm force train`` ends with the same step.

Training, evaluation and the shear fit on simulated pairs are :mod:`sim.tactile.feats_training`'s; this module
parses the options, calls it and prints.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt

from app.cli.arguments import int_at_least, non_negative_float
from app.cli.output import emit, progress
from farm_core.errors import ConfigurationError, DataError
from sim.tactile.feats_defaults import (
    DEFAULT_INPUT_STAGE,
    DEFAULT_SHEAR_SAMPLES,
    EVAL_SEED,
    INPUT_STAGES,
    MIN_SHEAR_SAMPLES,
    SHEAR_SEED,
)

DEFAULT_SAMPLES = 12000
DEFAULT_STEPS = 20000
DEFAULT_EVAL_SAMPLES = 200
DEFAULT_TIME_LIMIT_S = 4800.0
TRAIN_SEED = 0
DEFAULT_POSITION_CODE = 0.0
DEFAULT_BATCH_SIZE = 8
DEFAULT_THREADS = 2


def register(sub: Any) -> None:
    """Add ``farm force`` and its actions (estimate, train, evaluate, calibrate-shear) to ``sub``."""
    parser = sub.add_parser("force", help="FEATS force estimation and the sim-trained estimator")
    fsub = parser.add_subparsers(dest="force_command", required=True, metavar="ACTION")
    _register_estimate(fsub)
    _register_train(fsub)
    _register_evaluate(fsub)
    _register_calibrate_shear(fsub)


def _register_estimate(fsub: Any) -> None:
    """``farm force estimate``: its options."""
    est = fsub.add_parser("estimate", help="estimate the force of one tactile image")
    est.add_argument("--image", required=True, help="tactile image (PNG/JPEG; 320x240 FEATS crop unless --raw)")
    est.add_argument("--weights", default=None, help="weights (.safetensors, or FEATS .pt/.pth); default: shipped")
    est.add_argument("--norm", default=None, help="normalisation (FEATS .npy or JSON); default: next to weights")
    est.add_argument("--raw", action="store_true", help="the image is a raw sensor frame: apply the FEATS crop")
    est.add_argument(
        "--reference",
        default=None,
        help="a no-contact frame of the same sensor: its marker dots are the reference the shear is read against"
        " (weights with a marker shear; default: the simulated sensor's pattern)",
    )
    est.add_argument("--out", default=None, help="write a PNG of the input and the three force channels")
    est.add_argument("--json", action="store_true", help="print one JSON object on standard output")
    est.set_defaults(handler=_estimate)


def _register_train(fsub: Any) -> None:
    """``farm force train``: its options."""
    tr = fsub.add_parser("train", help="train the FEATS network on simulated tactile data")
    tr.add_argument("--out", required=True, help="output folder for sim_feats.safetensors and sim_feats.json")
    tr.add_argument(
        "--samples", type=int_at_least(1), default=DEFAULT_SAMPLES, help="distinct simulated training samples"
    )
    tr.add_argument("--steps", type=int_at_least(1), default=DEFAULT_STEPS, help="optimiser steps")
    tr.add_argument(
        "--fresh-per-step",
        type=int_at_least(0),
        default=None,
        help="newly drawn samples per step until --samples were drawn, the rest of the batch replayed"
        " (default: FeatsTrainConfig's; --batch-size: every step all new data)",
    )
    tr.add_argument("--batch-size", type=int_at_least(1), default=DEFAULT_BATCH_SIZE)
    tr.add_argument("--eval-samples", type=int_at_least(1), default=DEFAULT_EVAL_SAMPLES, help="held-out samples")
    tr.add_argument("--threads", type=int_at_least(1), default=DEFAULT_THREADS, help="torch CPU threads")
    tr.add_argument(
        "--time-limit-s",
        type=non_negative_float,
        default=DEFAULT_TIME_LIMIT_S,
        help="wall-time budget of the training (the schedule adapts; 0 = steps only)",
    )
    tr.add_argument("--seed", type=int, default=TRAIN_SEED)
    tr.add_argument(
        "--init", default=None, help="start from these weights (.safetensors with its JSON) instead of scratch"
    )
    tr.add_argument("--lr", type=float, default=None, help="peak learning rate (default: FeatsTrainConfig.lr)")
    tr.add_argument(
        "--channel-weights",
        type=float,
        nargs=3,
        metavar=("SX", "SY", "NZ"),
        default=None,
        help="loss weights of shear x, shear y and normal z (default: FeatsTrainConfig.channel_weights)",
    )
    tr.add_argument(
        "--total-weight",
        type=non_negative_float,
        default=None,
        help="weight of the totals' loss (default: FeatsTrainConfig's)",
    )
    tr.add_argument(
        "--input-stage",
        choices=INPUT_STAGES,
        default=DEFAULT_INPUT_STAGE,
        help="the stage in front of the network (ignored with --init, which keeps its own)",
    )
    tr.add_argument(
        "--position-code",
        type=float,
        default=DEFAULT_POSITION_CODE,
        help="grey levels of the highpass stage's position ramps (0: none; only with --input-stage highpass)",
    )
    tr.add_argument(
        "--shear-samples",
        type=int_at_least(MIN_SHEAR_SAMPLES),
        default=DEFAULT_SHEAR_SAMPLES,
        help="presses the marker-shear gain is fitted on",
    )
    tr.add_argument("--json", action="store_true", help="print one JSON object on standard output")
    tr.set_defaults(handler=_train)


def _register_evaluate(fsub: Any) -> None:
    """``farm force evaluate``: its options."""
    ev = fsub.add_parser("evaluate", help="held-out errors of weights on simulated tactile data, and their floor")
    ev.add_argument("--weights", default=None, help="weights (.safetensors with its JSON, or FEATS); default: shipped")
    ev.add_argument("--norm", default=None, help="normalisation (FEATS .npy or JSON); default: next to weights")
    ev.add_argument("--samples", type=int_at_least(1), default=DEFAULT_EVAL_SAMPLES, help="held-out samples")
    ev.add_argument("--seed", type=int, default=EVAL_SEED, help="generator seed (default: the training's held-out)")
    ev.add_argument(
        "--look",
        choices=("randomised", "nominal"),
        default="randomised",
        help="randomised sensor looks (as in training) or the simulated rig's own",
    )
    ev.add_argument("--json", action="store_true", help="print one JSON object on standard output")
    ev.set_defaults(handler=_evaluate)


def _register_calibrate_shear(fsub: Any) -> None:
    """``farm force calibrate-shear``: its options."""
    cs = fsub.add_parser("calibrate-shear", help="fit the marker-motion shear of sim-trained weights")
    cs.add_argument("--weights", required=True, help="weights (.safetensors with its JSON config, updated in place)")
    cs.add_argument(
        "--samples",
        type=int_at_least(MIN_SHEAR_SAMPLES),
        default=DEFAULT_SHEAR_SAMPLES,
        help="simulated presses to fit on",
    )
    cs.add_argument("--seed", type=int, default=SHEAR_SEED)
    cs.add_argument("--eval-samples", type=int_at_least(1), default=DEFAULT_EVAL_SAMPLES, help="held-out samples")
    cs.add_argument("--json", action="store_true", help="print one JSON object on standard output")
    cs.set_defaults(handler=_calibrate_shear)


# -- estimate -----------------------------------------------------------------------------------------
def _read_rgb(path: str) -> npt.NDArray[np.uint8]:
    bgr = cv2.imread(path, cv2.IMREAD_COLOR)
    if bgr is None:
        raise DataError(f"cannot read image '{path}' (expected a PNG/JPEG tactile frame)")
    return np.ascontiguousarray(bgr[..., ::-1])


def _estimate(args: argparse.Namespace) -> int:
    from farm_core.force.estimator import SIM_WEIGHTS, ForceEstimator
    from farm_core.force.force_image import force_channels_picture
    from farm_core.force.preprocess import feats_crop

    image = _read_rgb(args.image)
    reference = _read_rgb(args.reference) if args.reference else None  # read before the model loads
    estimator = ForceEstimator.load(args.weights or SIM_WEIGHTS, args.norm)
    crop = feats_crop(image) if args.raw else image
    if reference is not None:
        estimator.set_marker_reference(reference, raw=args.raw)
    est = estimator.estimate(crop)
    result: dict[str, Any] = {
        "image": args.image,
        "weights": str(args.weights or SIM_WEIGHTS),
        "fx_n": round(est.fx_n, 4),
        "fy_n": round(est.fy_n, 4),
        "fz_n": round(est.fz_n, 4),
        "max_cell_normal_n": round(float(est.grid_n[2].min()), 4),
    }
    if args.out:
        pic = force_channels_picture(crop, est.grid_n)
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(args.out, pic[..., ::-1])
        result["out"] = args.out
    emit(result, args.json)
    return 0


# -- evaluate, train, calibrate-shear ----------------------------------------------------------------
def _evaluate(args: argparse.Namespace) -> int:
    from farm_core.force.estimator import SIM_WEIGHTS
    from sim.tactile.feats_training import evaluate_weights

    result = evaluate_weights(args.weights or SIM_WEIGHTS, args.norm, args.samples, args.seed, args.look, progress)
    emit(result, args.json)
    return 0


def _train_overrides(args: argparse.Namespace) -> dict[str, Any]:
    """The :class:`~farm_core.force.training.FeatsTrainConfig` fields the options set beyond the sizes, after
    checking every option: bad input stops here, before anything is imported, drawn or written."""
    if args.samples < args.batch_size:
        raise ConfigurationError("--samples must be >= --batch-size")
    if args.position_code and args.input_stage != "highpass":
        raise ConfigurationError("--position-code applies to --input-stage highpass only")
    if args.init and not Path(args.init).is_file():
        raise DataError(f"--init: '{args.init}' does not exist (a .safetensors checkpoint with its JSON next to it)")
    extra_cfg: dict[str, Any] = {"lr": args.lr} if args.lr else {}
    if args.channel_weights is not None:
        if any(w < 0 for w in args.channel_weights) or not any(w > 0 for w in args.channel_weights):
            raise ConfigurationError("--channel-weights takes 3 non-negative numbers, not all 0")
        extra_cfg["channel_weights"] = tuple(args.channel_weights)
    if args.fresh_per_step is not None:
        if args.fresh_per_step > args.batch_size:
            raise ConfigurationError("--fresh-per-step must be between 0 and --batch-size")
        extra_cfg["fresh_per_step"] = args.fresh_per_step
    if args.total_weight is not None:
        extra_cfg["total_weight"] = args.total_weight
    return extra_cfg


def _train(args: argparse.Namespace) -> int:
    extra_cfg = _train_overrides(args)
    from farm_core.force.training import FeatsTrainConfig
    from sim.tactile.feats_training import SimFeatsRun, train_sim_feats

    cfg = FeatsTrainConfig(
        **extra_cfg,
        steps=args.steps,
        batch_size=args.batch_size,
        buffer_size=args.samples,
        threads=args.threads,
        seed=args.seed,
        time_limit_s=args.time_limit_s or None,
    )
    run = SimFeatsRun(
        out=Path(args.out),
        config=cfg,
        input_stage=args.input_stage,
        position_code=args.position_code,
        init=args.init,
        eval_samples=args.eval_samples,
        shear_samples=args.shear_samples,
    )
    emit(train_sim_feats(run, progress), args.json)
    return 0


def _calibrate_shear(args: argparse.Namespace) -> int:
    from sim.tactile.feats_training import recalibrate_shear

    emit(recalibrate_shear(Path(args.weights), args.samples, args.seed, args.eval_samples, progress), args.json)
    return 0
