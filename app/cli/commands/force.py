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
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt

from app.cli.arguments import int_at_least, non_negative_float
from app.cli.output import emit, progress
from farm_core.atomic_files import write_json_atomic
from farm_core.errors import ConfigurationError, DataError
from farm_core.previous_runs import archive_outputs

DEFAULT_SAMPLES = 12000
DEFAULT_STEPS = 20000
DEFAULT_EVAL_SAMPLES = 200
DEFAULT_TIME_LIMIT_S = 4800.0
TRAIN_SEED = 0
#: the input stage the estimator is trained with: "cell-aligned" (CellAlignedHighPass, the shipped
#: weights) or "highpass" (ContactHighPass, the layout of the first sim-trained weights)
INPUT_STAGES = ("cell-aligned", "highpass")
DEFAULT_INPUT_STAGE = "cell-aligned"
DEFAULT_POSITION_CODE = 0.0
DEFAULT_BATCH_SIZE = 8
DEFAULT_THREADS = 2
EVAL_SEED = 12345
#: simulated presses the marker-shear gain is fitted on, and their seed (neither the training's nor EVAL_SEED)
DEFAULT_SHEAR_SAMPLES = 400
#: the fewest simulated presses the marker-shear gain is fitted on (one gain: a few presses already fit it,
#: fewer leave it to the presses' noise)
MIN_SHEAR_SAMPLES = 10
SHEAR_SEED = 999
#: what a training run writes into --out (weights, then their config with the normalisation and stage)
TRAINED_FILES = ("sim_feats.safetensors", "sim_feats.json")


def register(sub: Any) -> None:
    parser = sub.add_parser("force", help="FEATS force estimation and the sim-trained estimator")
    fsub = parser.add_subparsers(dest="force_command", required=True, metavar="ACTION")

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
        " (default: TrainConfig's; --batch-size: every step all new data)",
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
    tr.add_argument("--lr", type=float, default=None, help="peak learning rate (default: TrainConfig.lr)")
    tr.add_argument(
        "--channel-weights",
        type=float,
        nargs=3,
        metavar=("SX", "SY", "NZ"),
        default=None,
        help="loss weights of shear x, shear y and normal z (default: TrainConfig.channel_weights)",
    )
    tr.add_argument(
        "--total-weight",
        type=non_negative_float,
        default=None,
        help="weight of the totals' loss (default: TrainConfig's)",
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


# -- train --------------------------------------------------------------------------------------------
def _draw_fn(seed: int, transform: Any = None, nominal: bool = False) -> Any:
    """``draw(n)``: n simulated (image, grid) pairs; images passed through ``transform`` when given;
    ``nominal``: every sample with the simulated rig's sensor look (no appearance randomisation)."""
    from sim.tactile.dataset import DatasetConfig, TactileDataGenerator

    gen = TactileDataGenerator(DatasetConfig(randomize_appearance=not nominal), seed=seed)

    def draw(n: int) -> tuple[npt.NDArray[np.uint8], npt.NDArray[np.float64]]:
        samples = [gen.sample() for _ in range(n)]
        images = [transform(s.image) if transform else s.image for s in samples]
        return np.stack(images), np.stack([s.grid_n for s in samples])

    return draw


def fz_floor(grids: npt.NDArray[np.float64], nominal: bool) -> dict[str, float]:
    """The normal-force error floor of held-out samples with ground-truth ``grids`` (N x 3 x 24 x 32, N per
    cell): what no estimator can beat because the frame does not show the gel's stiffness or the lights'
    gain (:mod:`sim.tactile.force_floor`), in N and as a fraction of the mean ``|fz|``."""
    from sim.tactile.dataset import DatasetConfig
    from sim.tactile.force_floor import fz_mae_floor_n, relative_floor

    config = DatasetConfig(randomize_appearance=not nominal)
    return {
        "fz_mae_floor_n": fz_mae_floor_n(grids[:, 2].sum(axis=(1, 2)), config),
        "fz_mae_floor_fraction": relative_floor(config),
    }


def heldout_nominal(estimator: Any, samples: int) -> dict[str, Any]:
    """Held-out errors (:func:`farm_core.force.training.evaluate`) on ``samples`` pairs rendered with the
    simulated rig's own sensor look, the appearance its tactile sensor produces (the training and the
    ``heldout`` set randomise it to stand for other sensors)."""
    from farm_core.force.training import evaluate

    progress(f"force train: evaluating on {samples} held-out samples with the simulated rig's sensor look")
    images, grids = _draw_fn(EVAL_SEED, nominal=True)(samples)
    floor = fz_floor(grids, nominal=True)
    return evaluate(estimator, images, grids) | floor | {"seed": EVAL_SEED, "appearance": "nominal"}


def _evaluate(args: argparse.Namespace) -> int:
    from farm_core.force.estimator import SIM_WEIGHTS, ForceEstimator
    from farm_core.force.training import evaluate

    weights = args.weights or SIM_WEIGHTS
    estimator = ForceEstimator.load(weights, args.norm)
    nominal = args.look == "nominal"
    progress(f"force evaluate: {args.samples} simulated samples (seed {args.seed}, {args.look} sensor look)")
    images, grids = _draw_fn(args.seed, nominal=nominal)(args.samples)
    metrics = evaluate(estimator, images, grids)
    emit(
        {"weights": str(weights), "seed": args.seed, "appearance": args.look} | metrics | fz_floor(grids, nominal),
        args.json,
    )
    return 0


def _train_overrides(args: argparse.Namespace) -> dict[str, Any]:
    """The :class:`~farm_core.force.training.TrainConfig` fields the options set beyond the sizes, after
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
    import torch

    from farm_core.force.estimator import ForceEstimator, save_checkpoint
    from farm_core.force.training import TrainConfig, evaluate, normalization_from_grids, train_feats

    torch.set_num_threads(args.threads)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    progress(f"force train: pilot draw for the normalisation (pid {os.getpid()})")
    from farm_core.force.preprocess import CellAlignedHighPass, ContactHighPass

    # sensor-independent input stage, stored in the checkpoint config
    swap: ContactHighPass | CellAlignedHighPass = CellAlignedHighPass()
    if args.input_stage == "highpass":
        swap = ContactHighPass(position_code=args.position_code)
    init_model = None
    if args.init:
        init = ForceEstimator.load(args.init, backend="eager")
        init_model, norm = init.model.float(), init.normalization
        if isinstance(init.input_transform, ContactHighPass | CellAlignedHighPass):
            swap = init.input_transform  # the stage the init weights were trained with
        for p in init_model.parameters():
            p.requires_grad_(True)
    else:
        pilot_imgs, pilot_grids = _draw_fn(args.seed + 1000)(300)
        norm = normalization_from_grids(pilot_grids)
        del pilot_imgs
    cfg = TrainConfig(
        **extra_cfg,
        steps=args.steps,
        batch_size=args.batch_size,
        buffer_size=args.samples,
        threads=args.threads,
        seed=args.seed,
        time_limit_s=args.time_limit_s or None,
    )

    def report(p: dict[str, Any]) -> None:
        progress(
            f"step {p['step']:5d} loss {p['loss']:.5f} grid {p['loss_grid']:.5f} fz_rmse {p['fz_rmse_n']:.3f} N "
            f"lr {p['lr']:.2e} {p['elapsed_s']:.0f} s"
        )

    window = None
    if isinstance(swap, CellAlignedHighPass):  # its images are one grey outside the head's centre
        from farm_core.force.preprocess import CELL_ALIGNED_BACKGROUND_U8

        window = (swap.content_region, CELL_ALIGNED_BACKGROUND_U8 / 255.0)
    model, history = train_feats(_draw_fn(args.seed, swap), norm, cfg, progress=report, model=init_model, window=window)
    history["init"] = str(args.init) if args.init else None
    if args.init:
        # the run that made the init weights, so the JSON keeps the whole chain that reproduces them
        init_cfg = Path(args.init).with_suffix(".json")
        if init_cfg.is_file():
            prior = json.loads(init_cfg.read_text())
            history["init_training"] = prior.get("training")
            history["init_heldout"] = prior.get("heldout")
    # weights already in --out (an earlier run, or the --init weights themselves) are moved aside, not
    # written over
    moved_to = archive_outputs(out, TRAINED_FILES)
    if moved_to is not None:
        progress(f"force train: the weights that were in {out} are now in {moved_to}")
        if args.init and Path(args.init).resolve().parent == out.resolve() and Path(args.init).name in TRAINED_FILES:
            history["init"] = str(moved_to / Path(args.init).name)
    estimator = ForceEstimator(model, norm, input_transform=swap)
    progress(f"force train: evaluating on {args.eval_samples} held-out samples")
    ev_imgs, ev_grids = _draw_fn(EVAL_SEED)(args.eval_samples)
    metrics_fp32 = evaluate(estimator, ev_imgs, ev_grids)
    path = save_checkpoint(
        model,
        norm,
        out / TRAINED_FILES[0],
        extra={"training": history, "data": {"generator": "sim.tactile.dataset", "seed": args.seed}},
        input_transform=swap,
    )
    cfg_path = path.with_suffix(".json")
    shear_note = "not needed: the network sees the marker dots"
    if isinstance(swap, CellAlignedHighPass | ContactHighPass):  # the stage hides the dots: shear from them
        try:
            calibrate_marker_shear(path, args.shear_samples, SHEAR_SEED)
            shear_note = f"fitted on {args.shear_samples} presses"
        except DataError as err:  # e.g. a network too short-trained to see any press: no shear, still weights
            shear_note = f"not fitted ({err}); run farm force calibrate-shear on better weights"
            progress(f"force train: marker shear {shear_note}")
    # the stored (fp16) weights, with their marker shear, are what ships: evaluate those
    stored = ForceEstimator.load(path)
    metrics = evaluate(stored, ev_imgs, ev_grids)
    data = json.loads(cfg_path.read_text())
    data["heldout"] = (
        metrics | fz_floor(ev_grids, nominal=False) | {"seed": EVAL_SEED, "fp32_fz_mae_n": metrics_fp32["fz_mae_n"]}
    )
    data["heldout_nominal"] = heldout_nominal(stored, args.eval_samples)
    write_json_atomic(cfg_path, data, allow_nan=True)  # the only copy of the normalisation and the stage
    emit(
        {
            "weights": str(path),
            "config": str(cfg_path),
            "steps_done": history["steps_done"],
            "samples_drawn": history["samples_drawn"],
            "train_seconds": round(history["train_seconds"], 1),
            "heldout": data["heldout"],
            "heldout_nominal": data["heldout_nominal"],
            "marker_shear": shear_note,
            "earlier_weights_moved_to": str(moved_to) if moved_to is not None else None,
        },
        args.json,
    )
    return 0


# -- calibrate-shear ----------------------------------------------------------------------------------
def calibrate_marker_shear(weights: Path, samples: int, seed: int) -> dict[str, Any]:
    """Fit the marker-shear gain of ``weights`` on ``samples`` simulated presses (seed ``seed``) and write the
    ``marker_shear`` entry of its JSON config; returns that entry with the fit's sample count."""
    from farm_core.force.estimator import MARKER_SHEAR_KEY, ForceEstimator, checkpoint_config_path
    from farm_core.force.marker_shear import MarkerShear, fit_gain
    from sim.tactile.dataset import TactileDataGenerator
    from sim.tactile.render import load_nocontact_rgb

    if samples < MIN_SHEAR_SAMPLES:
        raise ConfigurationError(f"--samples must be >= {MIN_SHEAR_SAMPLES}")
    estimator = ForceEstimator.load(weights)
    estimator.shear = None  # the network's normal grid is what the shear is read against
    probe = MarkerShear.from_frame(load_nocontact_rgb(), 1.0)  # the simulated sensor's dot pattern
    gen = TactileDataGenerator(seed=seed)
    features, totals = [], []
    progress(f"force calibrate-shear: fitting on {samples} simulated presses (seed {seed})")
    for _ in range(samples):
        s = gen.sample()
        normal = estimator.estimate(s.image).grid_n[2]
        features.append(probe.displacement_feature(s.image, normal))
        totals.append(s.total_n[:2])
    entry = MarkerShear(probe.reference_px, fit_gain(features, totals), probe.dot_ratio).to_dict()
    cfg_path = checkpoint_config_path(weights)
    data = json.loads(cfg_path.read_text())
    data[MARKER_SHEAR_KEY] = entry | {"fit": {"samples": samples, "seed": seed, "generator": "sim.tactile.dataset"}}
    write_json_atomic(cfg_path, data, allow_nan=True)  # the only copy of the normalisation and the stage
    return data[MARKER_SHEAR_KEY]


def _calibrate_shear(args: argparse.Namespace) -> int:
    from farm_core.force.estimator import ForceEstimator
    from farm_core.force.training import evaluate

    weights = Path(args.weights)
    if weights.suffix != ".safetensors" or not weights.with_suffix(".json").is_file():
        raise DataError(f"'{weights}' is not a .safetensors checkpoint with its JSON config next to it")
    entry = calibrate_marker_shear(weights, args.samples, args.seed)
    progress(f"force calibrate-shear: evaluating on {args.eval_samples} held-out samples")
    images, grids = _draw_fn(EVAL_SEED)(args.eval_samples)
    metrics = evaluate(ForceEstimator.load(weights), images, grids)
    mean_abs = np.abs(grids[:, :2].sum(axis=(2, 3))).mean(axis=0)
    cfg_path = weights.with_suffix(".json")
    data = json.loads(cfg_path.read_text())
    # the recorded held-out errors now include the marker shear (its other entries, e.g. fp32's, stay)
    data["heldout"] = dict(data.get("heldout") or {}) | metrics | {"seed": EVAL_SEED}
    write_json_atomic(cfg_path, data, allow_nan=True)  # the only copy of the normalisation and the stage
    emit(
        {
            "weights": str(weights),
            "gain_n_per_px3": entry["gain_n_per_px3"],
            "reference_dots": len(entry["reference_px"]),
            "heldout": metrics | {"seed": EVAL_SEED},
            "heldout_mean_abs_shear_n": [float(mean_abs[0]), float(mean_abs[1])],
        },
        args.json,
    )
    return 0
