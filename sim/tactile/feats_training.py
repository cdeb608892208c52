"""The sim-trained FEATS estimator: training, held-out evaluation and the marker-shear fit, on (tactile image,
force grid) pairs drawn from the simulated generator (:mod:`sim.tactile.dataset`).

``farm force train``, ``evaluate`` and ``calibrate-shear`` parse their options, call these and print what
they return; progress goes to the ``note`` callback each takes. The network's training loop itself is
sensor-independent and lives in :mod:`farm_core.force.training`.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import torch

from farm_core.atomic_files import write_json_atomic
from farm_core.errors import ConfigurationError, DataError
from farm_core.force.estimator import MARKER_SHEAR_KEY, ForceEstimator, checkpoint_config_path, save_checkpoint
from farm_core.force.marker_shear import MarkerShear, fit_gain
from farm_core.force.network import FeatsUNet
from farm_core.force.normalization import ForceNormalization
from farm_core.force.preprocess import CELL_ALIGNED_BACKGROUND_U8, CellAlignedHighPass, ContactHighPass
from farm_core.force.training import DrawFn, FeatsTrainConfig, evaluate, normalization_from_grids, train_feats
from farm_core.force.windowed import Region
from farm_core.previous_runs import archive_outputs
from sim.tactile.dataset import DatasetConfig, TactileDataGenerator
from sim.tactile.feats_defaults import (
    DEFAULT_INPUT_STAGE,
    EVAL_SEED,
    MIN_SHEAR_SAMPLES,
    SHEAR_SEED,
    TRAINED_FILES,
)
from sim.tactile.force_floor import fz_mae_floor_n, relative_floor
from sim.tactile.render import load_nocontact_rgb

#: where a run says what it is doing (``farm force`` prints it on standard error)
Note = Callable[[str], None]
#: the input stages in front of the network that hide the marker dots (so shear is read from them instead)
InputStage = ContactHighPass | CellAlignedHighPass
#: simulated pairs drawn for the normalisation of a run that starts from scratch
PILOT_SAMPLES = 300


def pair_sampler(seed: int, transform: Callable[[Any], Any] | None = None, nominal: bool = False) -> DrawFn:
    """``draw(n)``: n simulated (image, grid) pairs from a generator seeded ``seed``; images passed through
    ``transform`` when given; ``nominal``: every sample with the simulated rig's sensor look (no appearance
    randomisation)."""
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
    config = DatasetConfig(randomize_appearance=not nominal)
    return {
        "fz_mae_floor_n": fz_mae_floor_n(grids[:, 2].sum(axis=(1, 2)), config),
        "fz_mae_floor_fraction": relative_floor(config),
    }


def heldout_nominal(estimator: ForceEstimator, samples: int, note: Note) -> dict[str, Any]:
    """Held-out errors (:func:`farm_core.force.training.evaluate`) on ``samples`` pairs rendered with the
    simulated rig's own sensor look, the appearance its tactile sensor produces (the training and the
    ``heldout`` set randomise it to stand for other sensors)."""
    note(f"force train: evaluating on {samples} held-out samples with the simulated rig's sensor look")
    images, grids = pair_sampler(EVAL_SEED, nominal=True)(samples)
    floor = fz_floor(grids, nominal=True)
    return evaluate(estimator, images, grids) | floor | {"seed": EVAL_SEED, "appearance": "nominal"}


def evaluate_weights(
    weights: str | Path, norm: str | Path | None, samples: int, seed: int, look: str, note: Note
) -> dict[str, Any]:
    """Held-out errors of ``weights`` (normalisation ``norm``, None: next to them) on ``samples`` fresh
    simulated pairs of seed ``seed``, with ``look`` "randomised" (as in training) or "nominal" (the simulated
    rig's), and the floor of the normal-force error on them."""
    estimator = ForceEstimator.load(weights, norm)
    nominal = look == "nominal"
    note(f"force evaluate: {samples} simulated samples (seed {seed}, {look} sensor look)")
    images, grids = pair_sampler(seed, nominal=nominal)(samples)
    metrics = evaluate(estimator, images, grids)
    return {"weights": str(weights), "seed": seed, "appearance": look} | metrics | fz_floor(grids, nominal)


def calibrate_marker_shear(weights: Path, samples: int, seed: int, note: Note) -> dict[str, Any]:
    """Fit the marker-shear gain of ``weights`` on ``samples`` simulated presses (seed ``seed``) and write the
    ``marker_shear`` entry of its JSON config; returns that entry with the fit's sample count."""
    if samples < MIN_SHEAR_SAMPLES:
        raise ConfigurationError(f"--samples must be >= {MIN_SHEAR_SAMPLES}")
    estimator = ForceEstimator.load(weights)
    estimator.shear = None  # the network's normal grid is what the shear is read against
    probe = MarkerShear.from_frame(load_nocontact_rgb(), 1.0)  # the simulated sensor's dot pattern
    gen = TactileDataGenerator(seed=seed)
    features, totals = [], []
    note(f"force calibrate-shear: fitting on {samples} simulated presses (seed {seed})")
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
    result: dict[str, Any] = data[MARKER_SHEAR_KEY]
    return result


def recalibrate_shear(weights: Path, samples: int, seed: int, eval_samples: int, note: Note) -> dict[str, Any]:
    """Refit the marker shear of the checkpoint ``weights`` in place (:func:`calibrate_marker_shear`), then
    record its held-out errors with it on ``eval_samples`` pairs in its JSON config; returns the gain, the
    reference's dot count, those errors and the held-out mean absolute shear."""
    if weights.suffix != ".safetensors" or not weights.with_suffix(".json").is_file():
        raise DataError(f"'{weights}' is not a .safetensors checkpoint with its JSON config next to it")
    entry = calibrate_marker_shear(weights, samples, seed, note)
    note(f"force calibrate-shear: evaluating on {eval_samples} held-out samples")
    images, grids = pair_sampler(EVAL_SEED)(eval_samples)
    metrics = evaluate(ForceEstimator.load(weights), images, grids)
    mean_abs = np.abs(grids[:, :2].sum(axis=(2, 3))).mean(axis=0)
    cfg_path = weights.with_suffix(".json")
    data = json.loads(cfg_path.read_text())
    # the recorded held-out errors now include the marker shear (its other entries, e.g. fp32's, stay)
    data["heldout"] = dict(data.get("heldout") or {}) | metrics | {"seed": EVAL_SEED}
    write_json_atomic(cfg_path, data, allow_nan=True)  # the only copy of the normalisation and the stage
    return {
        "weights": str(weights),
        "gain_n_per_px3": entry["gain_n_per_px3"],
        "reference_dots": len(entry["reference_px"]),
        "heldout": metrics | {"seed": EVAL_SEED},
        "heldout_mean_abs_shear_n": [float(mean_abs[0]), float(mean_abs[1])],
    }


# -- train --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class SimFeatsRun:
    """One training run: ``config`` (its seed also seeds the drawn pairs), into ``out``; the input stage
    ``input_stage`` ("cell-aligned" or "highpass", whose position ramps are ``position_code`` grey levels)
    unless ``init`` weights are continued from, which keep their own; ``eval_samples`` held-out pairs and
    ``shear_samples`` presses for the marker-shear fit."""

    out: Path
    config: FeatsTrainConfig
    eval_samples: int
    shear_samples: int
    input_stage: str = DEFAULT_INPUT_STAGE
    position_code: float = 0.0
    init: str | None = None


def _starting_point(run: SimFeatsRun) -> tuple[InputStage, FeatsUNet | None, ForceNormalization]:
    """The input stage, the model to continue (None: from scratch) and the normalisation of ``run``: the init
    weights' own, or the stage asked for and a normalisation from a pilot draw."""
    # sensor-independent input stage, stored in the checkpoint config
    swap: InputStage = CellAlignedHighPass()
    if run.input_stage == "highpass":
        swap = ContactHighPass(position_code=run.position_code)
    if run.init is None:
        _, pilot_grids = pair_sampler(run.config.seed + 1000)(PILOT_SAMPLES)
        return swap, None, normalization_from_grids(pilot_grids)
    init = ForceEstimator.load(Path(run.init), backend="eager")
    init_model, norm = init.model.float(), init.normalization
    if isinstance(init.input_transform, ContactHighPass | CellAlignedHighPass):
        swap = init.input_transform  # the stage the init weights were trained with
    for p in init_model.parameters():
        p.requires_grad_(True)
    return swap, init_model, norm


def _step_reporter(note: Note) -> Callable[[dict[str, Any]], None]:
    """The training loop's progress callback: one line per report."""

    def report(p: dict[str, Any]) -> None:
        note(
            f"step {p['step']:5d} loss {p['loss']:.5f} grid {p['loss_grid']:.5f} fz_rmse {p['fz_rmse_n']:.3f} N "
            f"lr {p['lr']:.2e} {p['elapsed_s']:.0f} s"
        )

    return report


def _chain(history: dict[str, Any], init: str | None) -> None:
    """Record in ``history`` the init weights and the run that made them (from their JSON, when there), so
    the JSON keeps the whole chain that reproduces them."""
    history["init"] = str(init) if init else None
    if init:
        init_cfg = Path(init).with_suffix(".json")
        if init_cfg.is_file():
            prior = json.loads(init_cfg.read_text())
            history["init_training"] = prior.get("training")
            history["init_heldout"] = prior.get("heldout")


def _archive_earlier(run: SimFeatsRun, history: dict[str, Any], note: Note) -> Path | None:
    """Move weights already in ``run.out`` (an earlier run, or the init weights themselves) aside rather than
    writing over them; returns where they went (None: there were none), and points ``history["init"]``
    there when the init weights were among them."""
    out = run.out
    moved_to = archive_outputs(out, TRAINED_FILES)
    if moved_to is not None:
        note(f"force train: the weights that were in {out} are now in {moved_to}")
        init = Path(run.init) if run.init else None
        if init is not None and init.resolve().parent == out.resolve() and init.name in TRAINED_FILES:
            history["init"] = str(moved_to / init.name)
    return moved_to


def _fit_shear(path: Path, swap: InputStage, samples: int, note: Note) -> str:
    """Fit the marker shear of the saved weights at ``path`` when their stage hides the dots; returns what
    became of it (a network too short-trained to see any press gets none, and keeps its weights)."""
    if not isinstance(swap, CellAlignedHighPass | ContactHighPass):
        return "not needed: the network sees the marker dots"
    try:
        calibrate_marker_shear(path, samples, SHEAR_SEED, note)
        return f"fitted on {samples} presses"
    except DataError as err:
        shear_note = f"not fitted ({err}); run farm force calibrate-shear on better weights"
        note(f"force train: marker shear {shear_note}")
        return shear_note


def train_sim_feats(run: SimFeatsRun, note: Note) -> dict[str, Any]:
    """Train the FEATS network on simulated pairs, save it (fp16 ``sim_feats.safetensors`` and its JSON
    config, with the marker-shear fit and the held-out errors of the stored weights, randomised and
    nominal look) into ``run.out``, earlier weights there moved aside; returns where they are and how the
    run went."""
    cfg = run.config
    torch.set_num_threads(cfg.threads)
    out = run.out
    out.mkdir(parents=True, exist_ok=True)
    note(f"force train: pilot draw for the normalisation (pid {os.getpid()})")
    swap, init_model, norm = _starting_point(run)
    window: tuple[Region, float] | None = None
    if isinstance(swap, CellAlignedHighPass):  # its images are one grey outside the head's centre
        window = (swap.content_region, CELL_ALIGNED_BACKGROUND_U8 / 255.0)
    draw = pair_sampler(cfg.seed, swap)
    model, history = train_feats(draw, norm, cfg, progress=_step_reporter(note), model=init_model, window=window)
    _chain(history, run.init)
    moved_to = _archive_earlier(run, history, note)
    note(f"force train: evaluating on {run.eval_samples} held-out samples")
    ev_imgs, ev_grids = pair_sampler(EVAL_SEED)(run.eval_samples)
    metrics_fp32 = evaluate(ForceEstimator(model, norm, input_transform=swap), ev_imgs, ev_grids)
    path = save_checkpoint(
        model,
        norm,
        out / TRAINED_FILES[0],
        extra={"training": history, "data": {"generator": "sim.tactile.dataset", "seed": cfg.seed}},
        input_transform=swap,
    )
    shear_note = _fit_shear(path, swap, run.shear_samples, note)
    # the stored (fp16) weights, with their marker shear, are what ships: evaluate those
    stored = ForceEstimator.load(path)
    metrics = evaluate(stored, ev_imgs, ev_grids)
    cfg_path = path.with_suffix(".json")
    data = json.loads(cfg_path.read_text())
    data["heldout"] = (
        metrics | fz_floor(ev_grids, nominal=False) | {"seed": EVAL_SEED, "fp32_fz_mae_n": metrics_fp32["fz_mae_n"]}
    )
    data["heldout_nominal"] = heldout_nominal(stored, run.eval_samples, note)
    write_json_atomic(cfg_path, data, allow_nan=True)  # the only copy of the normalisation and the stage
    return {
        "weights": str(path),
        "config": str(cfg_path),
        "steps_done": history["steps_done"],
        "samples_drawn": history["samples_drawn"],
        "train_seconds": round(history["train_seconds"], 1),
        "heldout": data["heldout"],
        "heldout_nominal": data["heldout_nominal"],
        "marker_shear": shear_note,
        "earlier_weights_moved_to": str(moved_to) if moved_to is not None else None,
    }
