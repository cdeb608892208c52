"""Data-parallel training under ``torchrun``: the process group, the device of each process, the shard of
each batch a process reads, and the few collectives the trainer needs.

``torchrun --nproc-per-node N`` starts N copies of a command with ``WORLD_SIZE``, ``RANK`` and
``LOCAL_RANK`` in their environment; :func:`context_from_env` reads them (a plain process is rank 0 of a
world of 1, and nothing here does anything for it). :func:`setup` joins the process group (gloo on the
CPU, NCCL on CUDA, process ``LOCAL_RANK`` on GPU ``LOCAL_RANK``).

The batch size of the training configuration is the batch of *each* process: N processes at batch B
train as one process at batch N x B. Every process draws the same global sequence of sample indices
(:class:`ShardedBatchSampler`) and reads only its slice of each global batch, so the union of the
processes' batches at a step is the one-process batch at N x B.
"""

from __future__ import annotations

import inspect
import os
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from typing import Any

import torch
import torch.distributed as dist
from torch import nn
from torch.utils.data import Sampler

from farm_core.errors import ConfigurationError


@dataclass(frozen=True)
class DistributedContext:
    """Where this process stands in a data-parallel run (a plain process: rank 0 of 1)."""

    world_size: int = 1
    rank: int = 0
    local_rank: int = 0

    @property
    def enabled(self) -> bool:
        """True when several processes train together."""
        return self.world_size > 1

    @property
    def is_main(self) -> bool:
        """True for the process that writes metrics, checkpoints and summaries (rank 0)."""
        return self.rank == 0

    def rows(self, local_batch: int) -> slice:
        """This process's rows of a global batch of ``world_size * local_batch`` rows."""
        return slice(self.rank * local_batch, (self.rank + 1) * local_batch)


SINGLE = DistributedContext()


def _env_int(env: Mapping[str, str], name: str, default: int) -> int:
    text = env.get(name)
    if text is None or text == "":
        return default
    try:
        return int(text)
    except ValueError:
        raise ConfigurationError(
            f"{name}={text!r} is not an integer (torchrun sets it; unset it to train alone)"
        ) from None


def context_from_env(env: Mapping[str, str] | None = None) -> DistributedContext:
    """The context ``torchrun`` describes in ``env`` (default ``os.environ``); :data:`SINGLE` without it.

    Raises :class:`ConfigurationError` when the variables are not integers or are inconsistent.
    """
    e = os.environ if env is None else env
    world = _env_int(e, "WORLD_SIZE", 1)
    rank = _env_int(e, "RANK", 0)
    local = _env_int(e, "LOCAL_RANK", rank)
    if world < 1 or not 0 <= rank < world or local < 0:
        raise ConfigurationError(
            f"WORLD_SIZE={world}, RANK={rank}, LOCAL_RANK={local} do not describe a process of a run: "
            "start several processes with torchrun, or unset these variables to train alone"
        )
    if world == 1:
        return SINGLE
    return DistributedContext(world_size=world, rank=rank, local_rank=local)


def resolve_device(device: str | torch.device | None, ctx: DistributedContext) -> torch.device:
    """The device this process trains on: ``device`` as given, except that ``cuda`` without an index (or
    no device where a GPU is present) means GPU ``LOCAL_RANK`` in a data-parallel run."""
    if device is None:
        device = "cuda" if torch.cuda.is_available() else "cpu"
    dev = torch.device(device)
    if ctx.enabled and dev.type == "cuda" and dev.index is None:
        dev = torch.device("cuda", ctx.local_rank)
    return dev


def backend_for(device: torch.device) -> str:
    """The collective backend for ``device``: NCCL for CUDA, gloo otherwise."""
    return "nccl" if device.type == "cuda" else "gloo"


def setup(ctx: DistributedContext, device: torch.device) -> None:
    """Join the process group of a data-parallel run (a no-op alone or when already joined). Promises
    that afterwards the collectives below work and a CUDA ``device`` is the current one."""
    if not ctx.enabled:
        return
    if device.type == "cuda":
        torch.cuda.set_device(device)
    if dist.is_initialized():
        if dist.get_world_size() != ctx.world_size or dist.get_rank() != ctx.rank:
            raise ConfigurationError(
                f"the process group has rank {dist.get_rank()} of {dist.get_world_size()}, "
                f"the environment says {ctx.rank} of {ctx.world_size}"
            )
        return
    dist.init_process_group(
        backend=backend_for(device),
        rank=ctx.rank,
        world_size=ctx.world_size,
        device_id=device if device.type == "cuda" else None,
    )


def shutdown() -> None:
    """Leave the process group if this process joined one (safe to call always)."""
    if dist.is_available() and dist.is_initialized():
        dist.destroy_process_group()


def barrier(ctx: DistributedContext, device: torch.device) -> None:
    """Wait until every process of the run gets here (returns at once alone)."""
    if not ctx.enabled:
        return
    if device.type == "cuda":
        dist.barrier(device_ids=[device.index or 0])
    else:
        dist.barrier()


def mean_across(ctx: DistributedContext, value: torch.Tensor) -> float:
    """The mean of the scalar ``value`` over the processes (``value`` itself alone); the same number in
    every process."""
    if not ctx.enabled:
        return float(value)
    t = value.detach().float().reshape(1).clone()
    dist.all_reduce(t, op=dist.ReduceOp.SUM)
    return float(t) / ctx.world_size


def wrap_data_parallel(module: nn.Module, ctx: DistributedContext, device: torch.device) -> nn.Module:
    """``module`` under DistributedDataParallel (gradients averaged over the processes in backward);
    ``module`` itself alone. Buffers are not broadcast each step: the policy's buffers are constants."""
    if not ctx.enabled:
        return module
    device_ids = [device.index or 0] if device.type == "cuda" else None
    ddp = nn.parallel.DistributedDataParallel
    # torch renamed the option (2.14 warns about the old name); either way buffers are synced at init only
    no_sync = (
        "forward_sync_buffers" if "forward_sync_buffers" in inspect.signature(ddp).parameters else "broadcast_buffers"
    )
    options: dict[str, Any] = {no_sync: False}
    return ddp(module, device_ids=device_ids, **options)


class ShardedBatchSampler(Sampler[list[int]]):
    """Cuts the index sequence of ``sampler`` into global batches of ``world_size * batch_size`` and yields
    this process's ``batch_size`` indices of each (an incomplete last global batch is dropped).

    Every process must build ``sampler`` identically (same seeded generator), so that the processes'
    slices partition each global batch; with a world of 1 the batches are those of a plain
    ``DataLoader(batch_size=batch_size, drop_last=True)`` over ``sampler``.
    """

    def __init__(self, sampler: Sampler[int], batch_size: int, ctx: DistributedContext) -> None:
        self.sampler = sampler
        self.batch_size = batch_size
        self.ctx = ctx
        self.global_batch = batch_size * ctx.world_size

    def __iter__(self) -> Iterator[list[int]]:
        rows = self.ctx.rows(self.batch_size)
        chunk: list[int] = []
        for index in self.sampler:
            chunk.append(index)
            if len(chunk) == self.global_batch:
                yield chunk[rows]
                chunk = []

    def __len__(self) -> int:
        return len(self.sampler) // self.global_batch  # type: ignore[arg-type]
