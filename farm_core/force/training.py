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
class FeatsTrainConfig:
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


class _ReplayBuffer:
    """The last ``size`` drawn samples, which the batches reuse so that drawing does not dominate the step
    time; ``drawn`` counts every sample drawn so far."""

    def __init__(self, size: int) -> None:
        self.images = np.zeros((size, 240, 320, 3), np.uint8)
        self.grids = np.zeros((size, 3, 24, 32), np.float32)
        self.size = size
        self.filled = 0
        self.write = 0
        self.drawn = 0

    def next_batch(
        self, draw: DrawFn, cfg: FeatsTrainConfig, rng: np.random.Generator
    ) -> tuple[npt.NDArray[np.uint8], npt.NDArray[np.float32]]:
        """A batch of ``cfg.batch_size``: ``cfg.fresh_per_step`` newly drawn samples (a whole batch while the
        buffer holds less than one, none once ``size`` were drawn), the rest replayed from the buffer."""
        n_fresh = cfg.fresh_per_step if self.drawn < self.size else 0
        if self.filled < cfg.batch_size:
            n_fresh = cfg.batch_size
        imgs, grids = draw(n_fresh) if n_fresh else (self.images[:0], self.grids[:0])
        self.drawn += len(imgs)
        for i in range(len(imgs)):
            self.images[self.write], self.grids[self.write] = imgs[i], grids[i]
            self.write = (self.write + 1) % self.size
            self.filled = min(self.filled + 1, self.size)
        n_old = cfg.batch_size - len(imgs)
        if n_old <= 0:
            return imgs, grids.astype(np.float32)
        idx = rng.integers(0, self.filled, n_old)
        return np.concatenate([imgs, self.images[idx]]), np.concatenate([grids.astype(np.float32), self.grids[idx]])


class _Schedule:
    """The learning rate of each step: linear warm-up over ``warmup_steps``, then cosine decay to 2% of
    ``lr`` over the larger of the step and the time fraction of the run (started at construction)."""

    def __init__(self, cfg: FeatsTrainConfig) -> None:
        self.cfg = cfg
        self.t0 = time.monotonic()

    def elapsed_s(self) -> float:
        """Seconds since the run started."""
        return time.monotonic() - self.t0

    def out_of_time(self, step: int) -> bool:
        """Whether the run is past ``time_limit_s`` (never during the warm-up)."""
        limit = self.cfg.time_limit_s
        return limit is not None and self.elapsed_s() > limit and step > self.cfg.warmup_steps

    def fraction(self, step: int) -> float:
        """Fraction of the run done: by steps, or by time when a time limit comes first."""
        frac = step / max(1, self.cfg.steps)
        if self.cfg.time_limit_s is not None:
            frac = max(frac, self.elapsed_s() / self.cfg.time_limit_s)
        return min(1.0, frac)

    def lr(self, step: int) -> float:
        """The learning rate of ``step``."""
        cfg = self.cfg
        if step < cfg.warmup_steps:
            return cfg.lr * (step + 1) / cfg.warmup_steps
        return cfg.lr * (0.02 + 0.98 * 0.5 * (1 + math.cos(math.pi * self.fraction(step))))


def _channel_weights(cfg: FeatsTrainConfig) -> torch.Tensor:
    """``cfg.channel_weights`` as a tensor; raises ValueError unless they are 3 non-negative numbers, not
    all 0."""
    channel_w = torch.tensor(cfg.channel_weights, dtype=torch.float32)
    if channel_w.shape != (3,) or bool((channel_w < 0).any()) or not bool((channel_w > 0).any()):
        raise ValueError(f"channel_weights must be 3 non-negative numbers, not all 0, got {cfg.channel_weights}")
    return channel_w


def _loss(
    out: torch.Tensor, target: torch.Tensor, norm: ForceNormalization, channel_w: torch.Tensor, cfg: FeatsTrainConfig
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``(loss, grid term, predicted totals)`` of the network output ``out`` (normalised) against the
    ``target`` grids (N per cell): ``grid_weight`` times the channel-weighted MSE of the normalised grids plus
    ``total_weight`` times the channel-weighted squared error of the totals in units of ``total_scale_n``."""
    loss_grid = torch.mean(torch.mean((out - norm.normalize(target)) ** 2, dim=(0, 2, 3)) * channel_w)
    pred_tot = norm.unnormalize(out).sum(dim=(2, 3))
    loss_tot = torch.mean(((pred_tot - target.sum(dim=(2, 3))) / cfg.total_scale_n) ** 2 * channel_w)
    return cfg.grid_weight * loss_grid + cfg.total_weight * loss_tot, loss_grid, pred_tot


def _as_input(images: npt.NDArray[np.uint8]) -> torch.Tensor:
    """Images N x H x W x 3 uint8 as the network's input: N x 3 x H x W in [0, 1], channels last."""
    x = torch.from_numpy(images).permute(0, 3, 1, 2).float().div_(255.0)
    return x.contiguous(memory_format=torch.channels_last)


def train_feats(
    draw: DrawFn,
    norm: ForceNormalization,
    config: FeatsTrainConfig | None = None,
    progress: ProgressFn | None = None,
    model: FeatsUNet | None = None,
    window: tuple[Region, float] | None = None,
) -> tuple[FeatsUNet, dict[str, Any]]:
    """Train a FEATS network; returns it and a history dict (losses, steps done, seconds).

    ``window`` (content region, background in network units): the drawn images equal the background
    outside the region (the cell-aligned input stage), so each step runs the
    :class:`~farm_core.force.windowed.WindowedFeatsUNet` of the model: the same outputs and gradients for
    about a third of the time."""
    cfg = config or FeatsTrainConfig()
    torch.manual_seed(cfg.seed)
    torch.set_num_threads(cfg.threads)
    rng = np.random.default_rng(cfg.seed)
    if model is None:
        model = FeatsUNet()
        init_weights(model, norm)
    model = model.train().to(memory_format=torch.channels_last)
    net: nn.Module = WindowedFeatsUNet(model, *window) if window is not None else model
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    channel_w = _channel_weights(cfg)
    buffer = _ReplayBuffer(cfg.buffer_size)
    schedule = _Schedule(cfg)
    losses: list[float] = []
    running = 0.0
    for step in range(cfg.steps):
        if schedule.out_of_time(step):
            break
        images, grids = buffer.next_batch(draw, cfg, rng)
        target = torch.from_numpy(grids)
        for g in opt.param_groups:
            g["lr"] = schedule.lr(step)
        loss, loss_grid, pred_tot = _loss(net(_as_input(images)), target, norm, channel_w, cfg)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        losses.append(loss.item())
        running = 0.95 * running + 0.05 * losses[-1] if step else losses[-1]
        if progress is not None and (step % cfg.log_every == 0 or step == cfg.steps - 1):
            fz_err = pred_tot.detach()[:, 2] - target[:, 2].sum(dim=(1, 2))
            progress(
                {
                    "step": step,
                    "loss": running,
                    "loss_grid": loss_grid.item(),
                    "fz_rmse_n": float(torch.sqrt(torch.mean(fz_err**2))),
                    "lr": schedule.lr(step),
                    "elapsed_s": schedule.elapsed_s(),
                }
            )
    history = {
        "steps_done": len(losses),
        "samples_drawn": buffer.drawn,
        "final_loss": float(np.mean(losses[-20:])) if losses else float("nan"),
        "train_seconds": schedule.elapsed_s(),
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
