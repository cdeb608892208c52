"""Training and evaluation of the FEATS network on paired (tactile image, force grid) data.

The data source is a callable ``draw(n) -> (images Nx240x320x3 uint8 RGB, grids Nx3x24x32 N per cell)``
(in this project, the simulated generator ``sim.tactile.dataset``; farm_core does not import it). A replay
buffer reuses drawn samples so that generation does not dominate the step time.
Loss: MSE of the normalised grids plus a term on the channel totals (N), which is what the controller
uses.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import numpy.typing as npt
import torch
from torch import nn

from farm_core.force.estimator import ForceEstimator
from farm_core.force.network import FeatsUNet
from farm_core.force.normalization import ForceNormalization
from farm_core.force.windowed import Region, WindowedFeatsUNet

DrawFn = Callable[[int], tuple[npt.NDArray[np.uint8], npt.NDArray[np.float64]]]
ProgressFn = Callable[[dict[str, Any]], None]


INPUT_SCALE_AT_INIT = 4.0


@dataclass(frozen=True)
class TrainConfig:
    """``steps`` optimiser steps of ``batch_size`` samples, ``fresh_per_step`` of them newly drawn (the rest
    from a replay buffer) until ``buffer_size`` distinct samples were drawn, then only replayed; Adam with
    linear warm-up and cosine decay from ``lr``;
    ``grid_weight`` weighs the per-cell MSE of the normalised grids (the dense signal that teaches where force
    is) and ``total_weight`` the squared error of the channel totals (in units of ``total_scale_n``).
    ``channel_weights`` (shear x, shear y, normal z) weigh each channel in both terms: behind an input stage
    that removes the marker dots (:class:`~farm_core.force.preprocess.ContactHighPass`), shear is not
    observable, and its irreducible error would otherwise make up nearly all of the loss.
    ``time_limit_s`` bounds the wall time: the cosine schedule then follows the larger of the step and the time
    fraction, so a slow machine still ends at the low learning rate (after fewer steps)."""

    steps: int = 2000
    batch_size: int = 4
    fresh_per_step: int = 2
    buffer_size: int = 3000
    lr: float = 7.0e-4
    warmup_steps: int = 40
    grid_weight: float = 100.0
    total_weight: float = 0.2
    total_scale_n: float = 5.0
    channel_weights: tuple[float, float, float] = (1.0, 1.0, 1.0)
    threads: int = 2
    seed: int = 0
    log_every: int = 20
    time_limit_s: float | None = None


def normalization_from_grids(grids: npt.NDArray[np.float64], margin: float = 1.25) -> ForceNormalization:
    """A normalisation covering ``grids`` (N x 3 x 24 x 32) with a margin: shear symmetric about 0, normal
    from ``margin * min`` to 0."""
    sx = float(np.abs(grids[:, 0]).max()) * margin or 0.1
    sy = float(np.abs(grids[:, 1]).max()) * margin or 0.1
    zmin = float(grids[:, 2].min()) * margin or -0.1
    return ForceNormalization((-sx, -sy, zmin), (sx, sy, 0.0), source="sim-data")


def init_weights(model: FeatsUNet, norm: ForceNormalization) -> None:
    """He (Kaiming) initialisation so the signal neither dies nor explodes through the 18 unnormalised
    conv layers (PyTorch's default init shrinks it ~10x by the bottleneck), zero biases, and a head that
    starts at "no force" (its bias = the normalised value of a zero grid)."""
    for mod in model.modules():
        if isinstance(mod, nn.Conv2d):
            nn.init.kaiming_normal_(mod.weight, mode="fan_in", nonlinearity="relu")
            if mod.bias is not None:
                nn.init.zeros_(mod.bias)
        elif isinstance(mod, nn.ConvTranspose2d):  # k=2, s=2: each output sees in_channels inputs
            nn.init.kaiming_normal_(mod.weight, mode="fan_out", nonlinearity="relu")
            if mod.bias is not None:
                nn.init.zeros_(mod.bias)
    # the network sees frame / 255 (FEATS), i.e. a large positive offset: centre and scale the first
    # layer's view of it at init (equivalent to feeding 4 * (x - 0.5)), so its features start out
    # responding to image content instead of the offset
    first = model.encoder.enc_blocks[0].conv1
    assert isinstance(first, nn.Conv2d) and first.bias is not None
    with torch.no_grad():
        first.weight.mul_(INPUT_SCALE_AT_INIT)
        first.bias.copy_(-0.5 * first.weight.sum(dim=(1, 2, 3)))
    zero = norm.normalize(np.zeros((3, 1, 1)))[:, 0, 0]
    with torch.no_grad():
        bias = model.head.bias
        assert bias is not None
        bias.copy_(torch.as_tensor(zero, dtype=torch.float32))
        # zero head: the first outputs are exactly "no force", so the early loss does not push the
        # features towards a constant (dead) output to cancel a random one
        model.head.weight.zero_()


def train_feats(
    draw: DrawFn,
    norm: ForceNormalization,
    config: TrainConfig | None = None,
    progress: ProgressFn | None = None,
    model: FeatsUNet | None = None,
    window: tuple[Region, float] | None = None,
) -> tuple[FeatsUNet, dict[str, Any]]:
    """Train a FEATS network; returns it and a history dict (losses, steps done, seconds).

    ``window`` (content region, background in network units): the drawn images equal the background
    outside the region (the cell-aligned input stage), so each step runs the
    :class:`~farm_core.force.windowed.WindowedFeatsUNet` of the model: the same outputs and gradients for
    about a third of the time."""
    cfg = config or TrainConfig()
    torch.manual_seed(cfg.seed)
    torch.set_num_threads(cfg.threads)
    rng = np.random.default_rng(cfg.seed)
    if model is None:
        model = FeatsUNet()
        init_weights(model, norm)
    model = model.train().to(memory_format=torch.channels_last)
    net: nn.Module = WindowedFeatsUNet(model, *window) if window is not None else model
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    channel_w = torch.tensor(cfg.channel_weights, dtype=torch.float32)
    if channel_w.shape != (3,) or bool((channel_w < 0).any()) or not bool((channel_w > 0).any()):
        raise ValueError(f"channel_weights must be 3 non-negative numbers, not all 0, got {cfg.channel_weights}")

    def progress_fraction(step: int) -> float:
        """Fraction of the run done: by steps, or by time when a time limit comes first."""
        frac = step / max(1, cfg.steps)
        if cfg.time_limit_s is not None:
            frac = max(frac, (time.monotonic() - t0) / cfg.time_limit_s)
        return min(1.0, frac)

    def lr_at(step: int) -> float:
        if step < cfg.warmup_steps:
            return cfg.lr * (step + 1) / cfg.warmup_steps
        t = progress_fraction(step)
        return cfg.lr * (0.02 + 0.98 * 0.5 * (1 + math.cos(math.pi * t)))

    buf_img = np.zeros((cfg.buffer_size, 240, 320, 3), np.uint8)
    buf_grid = np.zeros((cfg.buffer_size, 3, 24, 32), np.float32)
    filled = 0
    write = 0
    drawn = 0
    t0 = time.monotonic()
    losses: list[float] = []
    running = 0.0
    step = 0
    for step in range(cfg.steps):
        if cfg.time_limit_s is not None and time.monotonic() - t0 > cfg.time_limit_s and step > cfg.warmup_steps:
            break
        n_fresh = cfg.fresh_per_step if drawn < cfg.buffer_size else 0
        if filled < cfg.batch_size:
            n_fresh = cfg.batch_size
        imgs, grids = draw(n_fresh) if n_fresh else (buf_img[:0], buf_grid[:0])
        drawn += len(imgs)
        for i in range(len(imgs)):
            buf_img[write], buf_grid[write] = imgs[i], grids[i]
            write = (write + 1) % cfg.buffer_size
            filled = min(filled + 1, cfg.buffer_size)
        n_old = cfg.batch_size - len(imgs)
        idx = rng.integers(0, filled, n_old) if n_old > 0 else np.zeros(0, int)
        bi = np.concatenate([imgs, buf_img[idx]]) if n_old > 0 else imgs
        bg = np.concatenate([grids.astype(np.float32), buf_grid[idx]]) if n_old > 0 else grids.astype(np.float32)
        x = torch.from_numpy(bi).permute(0, 3, 1, 2).float().div_(255.0).contiguous(memory_format=torch.channels_last)
        target = torch.from_numpy(bg)
        for g in opt.param_groups:
            g["lr"] = lr_at(step)
        out = net(x)
        loss_grid = torch.mean(torch.mean((out - norm.normalize(target)) ** 2, dim=(0, 2, 3)) * channel_w)
        pred_tot = norm.unnormalize(out).sum(dim=(2, 3))
        loss_tot = torch.mean(((pred_tot - target.sum(dim=(2, 3))) / cfg.total_scale_n) ** 2 * channel_w)
        loss = cfg.grid_weight * loss_grid + cfg.total_weight * loss_tot
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        losses.append(loss.item())
        running = 0.95 * running + 0.05 * losses[-1] if step else losses[-1]
        if progress is not None and (step % cfg.log_every == 0 or step == cfg.steps - 1):
            progress(
                {
                    "step": step,
                    "loss": running,
                    "loss_grid": loss_grid.item(),
                    "fz_rmse_n": float(
                        torch.sqrt(torch.mean((pred_tot.detach()[:, 2] - target[:, 2].sum(dim=(1, 2))) ** 2))
                    ),
                    "lr": lr_at(step),
                    "elapsed_s": time.monotonic() - t0,
                }
            )
    history = {
        "steps_done": len(losses),
        "samples_drawn": drawn,
        "final_loss": float(np.mean(losses[-20:])) if losses else float("nan"),
        "train_seconds": time.monotonic() - t0,
        "config": asdict(cfg),
        "windowed": window is not None,
    }
    return model.eval(), history


def evaluate(
    estimator: ForceEstimator,
    images: npt.NDArray[np.uint8],
    grids: npt.NDArray[np.float64],
    batch_size: int = 8,
) -> dict[str, Any]:
    """Errors of ``estimator`` on ``images`` against ground-truth ``grids`` (N per cell): mean absolute
    error of the totals (N) and per-cell RMSE per channel (N)."""
    preds: list[npt.NDArray[np.float32]] = []
    for i in range(0, len(images), batch_size):
        preds.extend(e.grid_n for e in estimator.estimate_batch(list(images[i : i + batch_size])))
    pred = np.stack(preds).astype(np.float64)
    gt = np.asarray(grids, dtype=np.float64)
    pt, gtt = pred.sum(axis=(2, 3)), gt.sum(axis=(2, 3))
    err = np.abs(pt - gtt)
    cell_rmse = np.sqrt(np.mean((pred - gt) ** 2, axis=(0, 2, 3)))
    return {
        "samples": len(images),
        "fx_mae_n": float(err[:, 0].mean()),
        "fy_mae_n": float(err[:, 1].mean()),
        "fz_mae_n": float(err[:, 2].mean()),
        "fz_max_abs_err_n": float(err[:, 2].max()),
        "cell_rmse_n": {
            "shear_x": float(cell_rmse[0]),
            "shear_y": float(cell_rmse[1]),
            "normal_z": float(cell_rmse[2]),
        },
        "fz_range_n": [float(gtt[:, 2].min()), float(gtt[:, 2].max())],
    }
