"""Training loop of the diffusion policy: AdamW, cosine schedule with warm-up, gradient clipping, EMA,
metrics as JSON lines, atomic safetensors checkpoints and resume from the latest one.

Output folder layout::

    OUT/metrics.jsonl            one JSON object per logged step
    OUT/checkpoints/step-NNNNNNN config.json + model.safetensors (EMA weights) + training state
    OUT/checkpoints/LATEST       name of the newest checkpoint

The randomness of a step (the diffusion noise and timesteps, the random crop offsets) is drawn for the
whole global batch from a generator seeded by the seed and the step, and each process takes its rows.
Under ``torchrun`` (:mod:`farm_core.policy.distributed`) N processes at batch B therefore train the same
run as one process at batch N x B, up to the order of floating-point sums: the same samples, the same
noise, the gradients averaged by DistributedDataParallel. Only rank 0 writes metrics and checkpoints; every
rank resumes from rank 0's latest checkpoint.
"""

from __future__ import annotations

import copy
import json
import logging
import math
import sys
import time
from collections.abc import Callable, Iterable, Iterator, Mapping
from contextlib import AbstractContextManager, ExitStack, nullcontext
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

import numpy as np
import torch
from diffusers.optimization import get_scheduler
from torch import Tensor, nn
from torch.utils.data import DataLoader, RandomSampler
from tqdm import tqdm

from farm_core.atomic_files import write_text_atomic
from farm_core.datasets.schema import ACTION, STATE
from farm_core.errors import ConfigurationError
from farm_core.policy.checkpoint import (
    latest_training_checkpoint,
    load_training_state,
    read_config,
    save_training_checkpoint,
)
from farm_core.policy.config import PolicyConfig, TrainConfig
from farm_core.policy.data import BatchedWindowSource, WindowSource
from farm_core.policy.diffusion import DiffusionPolicy
from farm_core.policy.distributed import (
    DistributedContext,
    ShardedBatchSampler,
    barrier,
    context_from_env,
    mean_across,
    resolve_device,
    setup,
    wrap_data_parallel,
)
from farm_core.policy.ema import EMA
from farm_core.policy.image_following import image_following
from farm_core.policy.relative import policy_stats
from farm_core.policy.validation import chunk_error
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
    #: processes that trained together (the batch of the run is ``world_size`` x the configured batch)
    world_size: int = 1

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
            "world_size": self.world_size,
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


def step_generator(seed: int, step: int) -> torch.Generator:
    """The CPU generator of the randomness of optimisation step ``step`` (counted from 0) of a run seeded
    ``seed``: the same in every process, independent of the data sampler's generator."""
    state = np.random.SeedSequence([seed % 2**63, step, 0x5EED]).generate_state(1, dtype=np.uint64)
    return torch.Generator().manual_seed(int(state[0] >> np.uint64(1)))


@dataclass
class StepDraws:
    """The random numbers of one step for one process's rows: noise ``(b, horizon, action_dim)``,
    timesteps ``(b,)`` and, per randomly cropped image feature, the crop offsets ``(top, left)`` each
    ``(b, n_obs)``."""

    noise: Tensor
    timesteps: Tensor
    crops: dict[str, tuple[Tensor, Tensor]]
    #: Gaussian noise (m) for the TCP position of every observation step ``(b, n_obs, 3)``, or None
    state_noise: Tensor | None = None


def draw_step(
    config: PolicyConfig,
    generator: torch.Generator,
    global_batch: int,
    rows: slice,
    image_hw: tuple[int, int] | None,
    noise_draws: int = 1,
) -> StepDraws:
    """Draw the step's randomness for all ``global_batch`` rows (noise, then timesteps, in the order of
    :meth:`DiffusionPolicy.compute_loss`, then the crop offsets when ``image_hw`` is larger than the crop)
    and keep ``rows``: a process gets the numbers its rows get in a one-process run of the global batch.
    With ``noise_draws`` K > 1 every row gets K noise samples and timesteps: ``noise (b * K, horizon,
    action_dim)`` and ``timesteps (b * K,)``, row i's draws at ``i * K .. i * K + K - 1``."""
    k = noise_draws
    noise = torch.randn((global_batch, k, config.horizon, config.action_dim), generator=generator)
    timesteps = torch.randint(0, config.num_train_timesteps, (global_batch, k), generator=generator).long()
    noise, timesteps = noise[rows].flatten(0, 1), timesteps[rows].flatten(0, 1)
    crops: dict[str, tuple[Tensor, Tensor]] = {}
    if image_hw is not None and config.crop_is_random and tuple(config.crop_shape) != image_hw:
        (h, w), (ch, cw) = image_hw, config.crop_shape
        for name in config.image_features:
            top = torch.randint(0, h - ch + 1, (global_batch, config.n_obs_steps), generator=generator)
            left = torch.randint(0, w - cw + 1, (global_batch, config.n_obs_steps), generator=generator)
            crops[name] = (top[rows], left[rows])
    state_noise: Tensor | None = None
    if config.state_position_noise_m > 0:
        state_noise = torch.randn((global_batch, config.n_obs_steps, 3), generator=generator)[rows]
        state_noise = state_noise * config.state_position_noise_m
    return StepDraws(noise, timesteps, crops, state_noise)


def add_position_noise(config: PolicyConfig, state: Tensor, noise: Tensor) -> Tensor:
    """``state (b, n_obs, D)`` with ``noise (b, n_obs, 3)`` (m) added to its x, y, z components.

    The action at a step is the next step's pose, so a policy can fit demonstrations by continuing the
    pose and velocity in its state and barely look at the images (the copycat problem of behaviour cloning
    from proprioceptive history); noise on the observed position makes that shortcut unreliable."""
    idx = [config.state_names.index(n) for n in ("x", "y", "z")]
    out = state.clone()
    out[..., idx] = out[..., idx] + noise.to(state.dtype)
    return out


def crop_images(batch: Mapping[str, Tensor], draws: StepDraws, size: tuple[int, int]) -> dict[str, Tensor]:
    """``batch`` with each image ``(b, n_obs, C, H, W)`` of ``draws.crops`` cut to ``size`` at its offsets
    (each image of each step its own crop, as the encoder's random crop does; the encoder leaves images
    of the crop size as they are)."""
    out = dict(batch)
    ch, cw = size
    for name, (top, left) in draws.crops.items():
        x = batch[name]
        tops, lefts = top.tolist(), left.tolist()
        out[name] = torch.stack(
            [
                torch.stack(
                    [x[i, j, :, t : t + ch, lf : lf + cw] for j, (t, lf) in enumerate(zip(ti, li, strict=True))]
                )
                for i, (ti, li) in enumerate(zip(tops, lefts, strict=True))
            ]
        )
    return out


class _LossModule(nn.Module):
    """The policy's training loss as a module's forward, so that DistributedDataParallel can wrap it."""

    def __init__(self, policy: DiffusionPolicy) -> None:
        super().__init__()
        self.policy = policy

    def forward(self, batch: Mapping[str, Tensor], noise: Tensor, timesteps: Tensor) -> Tensor:
        return self.policy.loss_with_draws(batch, noise, timesteps)


def archive_previous_run(out_dir: Path) -> Path | None:
    """Move an earlier run's checkpoints, metrics and result summary in ``out_dir`` to
    ``out_dir/previous-runs/<UTC time>/`` so that a run starting over there overwrites nothing; returns
    that folder, or None when there was nothing to move."""
    return archive_outputs(out_dir, ("checkpoints", METRICS_NAME, RESULT_NAME))


class Trainer:
    """Trains ``policy_config`` on ``dataset`` into ``out_dir`` (resuming from its latest checkpoint).

    ``dataset`` is any :class:`~farm_core.policy.data.WindowSource` whose windows have the policy's
    horizons; its ``stats`` become the policy's normalisation statistics.

    ``distributed`` (default: what ``torchrun`` put in the environment) makes this process one of a
    data-parallel run: it joins the process group, trains on its shard of every global batch of
    ``world_size x batch_size`` under DistributedDataParallel, and writes nothing unless it is rank 0.
    ``self.policy`` is always the plain module (EMA, checkpoints and inference use it).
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
        distributed: DistributedContext | None = None,
        val_dataset: WindowSource | None = None,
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
        #: held-out windows whose chunk error rank 0 logs every ``val_every`` steps (None: none)
        self.val_dataset = val_dataset if val_dataset is not None and len(val_dataset) > 0 else None
        self.out_dir = Path(out_dir)
        self.dist = distributed if distributed is not None else context_from_env()
        self.device = resolve_device(device, self.dist)
        setup(self.dist, self.device)
        self.out_dir.mkdir(parents=True, exist_ok=True)
        self.dataset_path = dataset_path
        torch.manual_seed(train_config.seed)  # the same initial weights in every process
        self.policy = DiffusionPolicy(policy_config, policy_stats(policy_config, dataset)).to(self.device)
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
        elif self.dist.is_main:
            self.archived_to = archive_previous_run(self.out_dir)
        self._seed_other_ranks()
        barrier(self.dist, self.device)  # rank 0 has archived, every rank has read the checkpoint
        self._loss: nn.Module = wrap_data_parallel(_LossModule(self.policy), self.dist, self.device)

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
        if "cuda" in rng and self.device.type == "cuda":
            torch.cuda.set_rng_state(rng["cuda"], self.device)
        self.step = step
        self.resumed_from = folder
        log.info("resumed from %s at step %d", folder, step)

    def _seed_other_ranks(self) -> None:
        """Give ranks other than 0 global RNG streams of their own (rank 0 keeps the one-process stream,
        which checkpoints save): anything drawn from the global RNG then differs between the shards."""
        if self.dist.is_main:
            return
        state = np.random.SeedSequence([self.tcfg.seed % 2**63, self.step, self.dist.rank, 0xDA7A]).generate_state(1)
        torch.manual_seed(int(state[0]))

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
            rng["cuda"] = torch.cuda.get_rng_state(self.device)
        return rng

    # -------------------------------------------------------------------- loop
    def batches(self, n_steps: int) -> Iterator[dict[str, torch.Tensor]]:
        """``n_steps`` random batches of ``batch_size`` (sampling with replacement, seeded by seed and start
        step). In a data-parallel run every process draws the same ``world_size x batch_size`` indices per
        step and loads only its slice of them."""
        if n_steps <= 0:
            return
        gen = torch.Generator().manual_seed(self.tcfg.seed * 1_000_003 + self.step)
        world = self.dist.world_size
        sampler = RandomSampler(
            self.dataset,
            replacement=True,
            num_samples=n_steps * self.tcfg.batch_size * world,
            generator=gen,
        )
        batch_sampler = ShardedBatchSampler(sampler, self.tcfg.batch_size, self.dist)
        if self.tcfg.num_workers == 0 and isinstance(self.dataset, BatchedWindowSource):
            # one gather per feature instead of per-item tensors and a collate (same batches)
            source: Iterable[dict[str, torch.Tensor]] = (self.dataset.get_batch(b) for b in batch_sampler)
        else:
            source = DataLoader(
                self.dataset,  # type: ignore[arg-type]
                batch_sampler=batch_sampler,
                num_workers=self.tcfg.num_workers,
                pin_memory=self.device.type == "cuda",
                persistent_workers=False,
            )
        for batch in source:
            yield {k: v.to(self.device, non_blocking=True) for k, v in batch.items()}

    def _step_inputs(self, batch: Mapping[str, Tensor]) -> tuple[dict[str, Tensor], Tensor, Tensor]:
        """This process's batch (randomly cropped when the policy crops at random), noise and timesteps of
        the current step, drawn as for the global batch (see :func:`draw_step`)."""
        local = int(batch[ACTION].shape[0])
        images = [batch[n] for n in self.pcfg.image_features if n in batch]
        hw = (int(images[0].shape[-2]), int(images[0].shape[-1])) if images else None
        gen = step_generator(self.tcfg.seed, self.step)
        draws = draw_step(
            self.pcfg, gen, local * self.dist.world_size, self.dist.rows(local), hw, self.tcfg.noise_draws
        )
        cropped = crop_images(batch, draws, self.pcfg.crop_shape) if draws.crops else dict(batch)
        if draws.state_noise is not None:
            cropped[STATE] = add_position_noise(self.pcfg, cropped[STATE], draws.state_noise.to(self.device))
        return cropped, draws.noise.to(self.device), draws.timesteps.to(self.device)

    def train_step(self, batch: Mapping[str, torch.Tensor]) -> tuple[float, float]:
        """One optimisation step; returns ``(loss, gradient norm before clipping)``, the loss being the
        mean over the processes of a data-parallel run (the same numbers in every process)."""
        self.policy.train()
        inputs, noise, timesteps = self._step_inputs(batch)
        with autocast_context(self.tcfg, self.device):
            loss = self._loss(inputs, noise, timesteps)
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
        return mean_across(self.dist, loss.detach()), float(grad_norm)

    def save(self) -> Path:
        """Write a training checkpoint of the current step (call it in rank 0 only)."""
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

    def _record(self, window: list[float], grad_norm: float, t0: float, t_log: float) -> dict[str, Any]:
        """The metrics record of the steps in ``window`` (throughput counts every process's samples)."""
        now = time.perf_counter()
        return {
            "step": self.step,
            "loss": sum(window) / len(window),
            "grad_norm": grad_norm,
            "lr": self.lr_scheduler.get_last_lr()[0],
            "ema_decay": self.ema.decay if self.ema is not None else None,
            "step_s": (now - t_log) / len(window),
            "samples_per_s": len(window) * self.tcfg.batch_size * self.dist.world_size / max(now - t_log, 1e-9),
            "time_s": now - t0,
        }

    def _validate(self, record: dict[str, Any]) -> None:
        """Add the held-out chunk error of the EMA policy to ``record`` at ``val_every`` steps and at the end."""
        if self.val_dataset is None or not (self.step % self.tcfg.val_every == 0 or self.step == self.tcfg.steps):
            return
        err = chunk_error(self.ema_policy, self.val_dataset)
        record.update({f"val_chunk_{k}": v for k, v in err.to_dict().items()})
        lengths = getattr(self.val_dataset, "sample_episode_lengths", None)
        follow = image_following(self.ema_policy, self.val_dataset, lengths()) if callable(lengths) else None
        if follow is not None:
            record.update({f"val_image_following_{k}": v for k, v in follow.to_dict().items()})

    def run(
        self,
        progress: bool = True,
        on_metrics: Callable[[dict[str, Any]], None] | None = None,
        on_checkpoint: Callable[[int, Path], None] | None = None,
    ) -> TrainResult:
        """Train up to ``train_config.steps``; logs every ``log_every``, saves every ``save_every`` and at
        the end. Returns a summary; ``on_metrics`` gets every metrics record, ``on_checkpoint`` the step and
        folder of every checkpoint saved. In a data-parallel run rank 0 alone shows progress, writes metrics
        and checkpoints and calls the callbacks; every rank returns the same summary once rank 0 has saved."""
        cfg = self.tcfg
        main = self.dist.is_main
        start = self.step
        metrics_path = self.out_dir / METRICS_NAME
        t0 = t_log = time.perf_counter()
        first_loss: float | None = None
        last_loss: float | None = None
        checkpoint: Path | None = self.resumed_from
        window: list[float] = []
        bar = tqdm(
            total=cfg.steps,
            initial=start,
            file=sys.stderr,
            disable=not (progress and main),
            desc="train",
            dynamic_ncols=True,
        )
        with ExitStack() as stack:
            mf: IO[str] | None = None
            if main:
                self._prepare_metrics(metrics_path)
                mf = stack.enter_context(metrics_path.open("a"))
            for batch in self.batches(max(0, cfg.steps - start)):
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
                    record = self._record(window, grad_norm, t0, t_log)
                    if main:
                        self._validate(record)
                    if mf is not None:
                        mf.write(json.dumps(record) + "\n")
                        mf.flush()
                        bar.set_postfix(loss=f"{record['loss']:.4f}")
                        if on_metrics is not None:
                            on_metrics(record)
                    window = []
                    t_log = time.perf_counter()
                if main and (self.step % cfg.save_every == 0 or self.step == cfg.steps):
                    checkpoint = self.save()
                    if on_checkpoint is not None:
                        on_checkpoint(self.step, checkpoint)
        bar.close()
        return self._finish(start, first_loss, last_loss, checkpoint, metrics_path, t0, on_checkpoint)

    def _finish(
        self,
        start: int,
        first_loss: float | None,
        last_loss: float | None,
        checkpoint: Path | None,
        metrics_path: Path,
        t0: float,
        on_checkpoint: Callable[[int, Path], None] | None = None,
    ) -> TrainResult:
        """Save the initial state when nothing was trained or saved before (rank 0), wait for rank 0, and
        summarise the run."""
        if checkpoint is None and self.dist.is_main:
            checkpoint = self.save()
            if on_checkpoint is not None:
                on_checkpoint(self.step, checkpoint)
        barrier(self.dist, self.device)
        if not self.dist.is_main:
            checkpoint = latest_training_checkpoint(self.out_dir)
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
            world_size=self.dist.world_size,
        )
