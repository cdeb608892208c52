"""Training loop of the diffusion policy: AdamW, cosine schedule with warm-up, gradient clipping, EMA,
metrics as JSON lines, atomic safetensors checkpoints and resume from the latest one.

Output folder layout::

    OUT/metrics.jsonl            one JSON object per logged step
    OUT/checkpoints/step-NNNNNNN config.json + model.safetensors (EMA weights) + training state
    OUT/checkpoints/LATEST       name of the newest checkpoint
"""

from __future__ import annotations

import copy
import json
import logging
import math
import sys
import time
from collections.abc import Callable, Iterator, Mapping
from contextlib import AbstractContextManager, nullcontext
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from diffusers.optimization import get_scheduler
from torch.utils.data import DataLoader, RandomSampler
from tqdm import tqdm

from farm_core.atomic_files import write_text_atomic
from farm_core.errors import ConfigurationError
from farm_core.policy.checkpoint import (
    latest_training_checkpoint,
    load_training_state,
    read_config,
    save_training_checkpoint,
)
from farm_core.policy.config import PolicyConfig, TrainConfig
from farm_core.policy.data import WindowSource
from farm_core.policy.diffusion import DiffusionPolicy
from farm_core.policy.ema import EMA
from farm_core.previous_runs import PREVIOUS_RUNS_DIR, archive_outputs

log = logging.getLogger(__name__)

METRICS_NAME = "metrics.jsonl"
#: the summary of the last run that ``farm train`` writes into OUT
RESULT_NAME = "train_result.json"


def default_device() -> torch.device:
    return torch.device("cuda" if torch.cuda.is_available() else "cpu")


@dataclass
class TrainResult:
    """Summary of a :meth:`Trainer.run`."""

    step: int
    start_step: int
    first_loss: float | None
    last_loss: float | None
    checkpoint: Path | None
    metrics_path: Path
    seconds: float
    device: str
    params: int

    def to_dict(self) -> dict[str, Any]:
        return {
            "step": self.step,
            "start_step": self.start_step,
            "first_loss": self.first_loss,
            "last_loss": self.last_loss,
            "checkpoint": str(self.checkpoint) if self.checkpoint else None,
            "metrics": str(self.metrics_path),
            "seconds": round(self.seconds, 3),
            "device": self.device,
            "params": self.params,
        }


def make_optimizer(policy: torch.nn.Module, cfg: TrainConfig, device: torch.device) -> torch.optim.AdamW:
    """AdamW; the fused kernel where torch has one for the device (CPU and CUDA)."""
    params = [p for p in policy.parameters() if p.requires_grad]
    kwargs: dict[str, Any] = {"lr": cfg.lr, "betas": cfg.betas, "eps": cfg.eps, "weight_decay": cfg.weight_decay}
    try:
        return torch.optim.AdamW(params, fused=device.type in ("cpu", "cuda"), **kwargs)
    except (RuntimeError, TypeError):  # pragma: no cover - torch without a fused kernel for this device
        return torch.optim.AdamW(params, **kwargs)


def autocast_context(cfg: TrainConfig, device: torch.device) -> AbstractContextManager[Any]:
    if cfg.mixed_precision == "bf16":
        return torch.autocast(device_type=device.type, dtype=torch.bfloat16)
    return nullcontext()


def archive_previous_run(out_dir: Path) -> Path | None:
    """Move an earlier run's checkpoints, metrics and result summary in ``out_dir`` to
    ``out_dir/previous-runs/<UTC time>/`` so that a run starting over there overwrites nothing; returns
    that folder, or None when there was nothing to move."""
    return archive_outputs(out_dir, ("checkpoints", METRICS_NAME, RESULT_NAME))


class Trainer:
    """Trains ``policy_config`` on ``dataset`` into ``out_dir`` (resuming from its latest checkpoint).

    ``dataset`` is any :class:`~farm_core.policy.data.WindowSource` whose windows have the policy's
    horizons; its ``stats`` become the policy's normalisation statistics.
    """

    def __init__(
        self,
        policy_config: PolicyConfig,
        train_config: TrainConfig,
        dataset: WindowSource,
        out_dir: str | Path,
        device: str | torch.device | None = None,
        resume: bool = True,
        dataset_path: str | None = None,
    ) -> None:
        if dataset.variant != policy_config.variant:
            raise ConfigurationError(
                f"dataset variant '{dataset.variant}' does not match --variant '{policy_config.variant}': "
                "build a dataset of that variant or pick its variant"
            )
        if len(dataset) == 0:
            raise ConfigurationError("the dataset has no samples: record and build a non-empty dataset")
        self.pcfg = policy_config
        self.tcfg = train_config
        self.dataset = dataset
        self.out_dir = Path(out_dir)
        self.out_dir.mkdir(parents=True, exist_ok=True)
        self.device = torch.device(device) if device is not None else default_device()
        self.dataset_path = dataset_path
        torch.manual_seed(train_config.seed)
        self.policy = DiffusionPolicy(policy_config, dataset.stats).to(self.device)
        for enc in self.policy.rgb_encoders:
            enc.use_channels_last()  # type: ignore[operator]
        self.policy.train()
        self.ema_policy = copy.deepcopy(self.policy).eval() if train_config.use_ema else self.policy
        self.ema = EMA(self.policy, self.ema_policy, train_config) if train_config.use_ema else None
        self.optimizer = make_optimizer(self.policy, train_config, self.device)
        self.lr_scheduler = get_scheduler(
            train_config.lr_scheduler,
            optimizer=self.optimizer,
            num_warmup_steps=train_config.warmup_steps,
            num_training_steps=max(1, train_config.steps),
        )
        self.step = 0
        self.resumed_from: Path | None = None
        #: where a run started over with ``resume=False`` moved the earlier run's files (None: nothing to move)
        self.archived_to: Path | None = None
        if resume:
            self._maybe_resume()
        else:
            self.archived_to = archive_previous_run(self.out_dir)

    # ------------------------------------------------------------------ resume
    def _maybe_resume(self) -> None:
        folder = latest_training_checkpoint(self.out_dir)
        if folder is None:
            return
        saved_pcfg, _, _, _ = read_config(folder)
        if saved_pcfg != self.pcfg:
            raise ConfigurationError(
                f"{self.out_dir} holds a checkpoint of a different policy configuration ({folder.name}): "
                "train into a new --out folder, or pass --no-resume to start over there (the earlier run is moved to "
                f"{PREVIOUS_RUNS_DIR}/)"
            )
        step, ema_step, rng = load_training_state(
            folder, self.policy, self.ema_policy, self.optimizer, self.lr_scheduler
        )
        if self.ema is not None:
            self.ema.optimization_step = ema_step
        if "torch" in rng:
            torch.set_rng_state(rng["torch"])
        if "cuda" in rng and torch.cuda.is_available():
            torch.cuda.set_rng_state(rng["cuda"])
        self.step = step
        self.resumed_from = folder
        log.info("resumed from %s at step %d", folder, step)

    def _prepare_metrics(self, path: Path) -> None:
        """A fresh run starts a new metrics file; a resumed one keeps the records up to its step (records
        logged after the checkpoint it resumes from are dropped, they will be logged again)."""
        if self.resumed_from is None or not path.is_file():
            path.write_text("")
            return
        kept = []
        for line in path.read_text().splitlines():
            try:
                if int(json.loads(line)["step"]) <= self.step:
                    kept.append(line)
            except (ValueError, KeyError, TypeError):
                continue
        write_text_atomic(path, "".join(k + "\n" for k in kept))  # the only copy of the records kept

    def _rng_state(self) -> dict[str, torch.Tensor]:
        rng = {"torch": torch.get_rng_state()}
        if self.device.type == "cuda":
            rng["cuda"] = torch.cuda.get_rng_state()
        return rng

    # -------------------------------------------------------------------- loop
    def batches(self, n_steps: int) -> Iterator[dict[str, torch.Tensor]]:
        """``n_steps`` random batches (sampling with replacement, seeded by seed and start step)."""
        if n_steps <= 0:
            return
        gen = torch.Generator().manual_seed(self.tcfg.seed * 1_000_003 + self.step)
        sampler = RandomSampler(
            self.dataset,
            replacement=True,
            num_samples=n_steps * self.tcfg.batch_size,
            generator=gen,
        )
        loader: DataLoader[dict[str, torch.Tensor]] = DataLoader(
            self.dataset,  # type: ignore[arg-type]
            batch_size=self.tcfg.batch_size,
            sampler=sampler,
            num_workers=self.tcfg.num_workers,
            drop_last=True,
            pin_memory=self.device.type == "cuda",
            persistent_workers=False,
        )
        for batch in loader:
            yield {k: v.to(self.device, non_blocking=True) for k, v in batch.items()}

    def train_step(self, batch: Mapping[str, torch.Tensor]) -> tuple[float, float]:
        """One optimisation step; returns ``(loss, gradient norm before clipping)``."""
        self.policy.train()
        with autocast_context(self.tcfg, self.device):
            loss = self.policy.compute_loss(batch)
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        grad_norm = torch.nn.utils.clip_grad_norm_(
            self.policy.parameters(), self.tcfg.grad_clip_norm, error_if_nonfinite=False, foreach=True
        )
        self.optimizer.step()
        self.lr_scheduler.step()
        if self.ema is not None:
            self.ema.step()
        self.step += 1
        return float(loss.detach()), float(grad_norm)

    def save(self) -> Path:
        extra = {
            "dataset": self.dataset_path,
            "dataset_features": {k: v.to_dict() for k, v in self.dataset.features.items()},
        }
        return save_training_checkpoint(
            self.out_dir,
            self.step,
            self.policy,
            self.ema_policy,
            self.tcfg,
            self.optimizer,
            self.lr_scheduler,
            self.ema.optimization_step if self.ema is not None else 0,
            self._rng_state(),
            extra=extra,
        )

    def run(
        self,
        progress: bool = True,
        on_metrics: Callable[[dict[str, Any]], None] | None = None,
    ) -> TrainResult:
        """Train up to ``train_config.steps``; logs every ``log_every``, saves every ``save_every`` and at
        the end. Returns a summary; ``on_metrics`` gets every metrics record."""
        cfg = self.tcfg
        start = self.step
        remaining = max(0, cfg.steps - start)
        metrics_path = self.out_dir / METRICS_NAME
        t0 = time.perf_counter()
        first_loss: float | None = None
        last_loss: float | None = None
        checkpoint: Path | None = self.resumed_from
        window: list[float] = []
        t_log = time.perf_counter()
        bar = tqdm(
            total=cfg.steps, initial=start, file=sys.stderr, disable=not progress, desc="train", dynamic_ncols=True
        )
        self._prepare_metrics(metrics_path)
        with metrics_path.open("a") as mf:
            for batch in self.batches(remaining):
                loss, grad_norm = self.train_step(batch)
                if not math.isfinite(loss):
                    raise ConfigurationError(
                        f"loss became {loss} at step {self.step}: lower --lr or check the dataset statistics"
                    )
                first_loss = loss if first_loss is None else first_loss
                last_loss = loss
                window.append(loss)
                bar.update(1)
                if self.step % cfg.log_every == 0 or self.step == cfg.steps:
                    now = time.perf_counter()
                    record = {
                        "step": self.step,
                        "loss": sum(window) / len(window),
                        "grad_norm": grad_norm,
                        "lr": self.lr_scheduler.get_last_lr()[0],
                        "ema_decay": self.ema.decay if self.ema is not None else None,
                        "step_s": (now - t_log) / len(window),
                        "samples_per_s": len(window) * cfg.batch_size / max(now - t_log, 1e-9),
                        "time_s": now - t0,
                    }
                    mf.write(json.dumps(record) + "\n")
                    mf.flush()
                    bar.set_postfix(loss=f"{record['loss']:.4f}")
                    if on_metrics is not None:
                        on_metrics(record)
                    window = []
                    t_log = now
                if self.step % cfg.save_every == 0 or self.step == cfg.steps:
                    checkpoint = self.save()
        bar.close()
        if checkpoint is None:  # nothing to do and nothing saved before: save the initial state
            checkpoint = self.save()
        return TrainResult(
            step=self.step,
            start_step=start,
            first_loss=first_loss,
            last_loss=last_loss,
            checkpoint=checkpoint,
            metrics_path=metrics_path,
            seconds=time.perf_counter() - t0,
            device=self.device.type,
            params=self.policy.num_parameters(),
        )
