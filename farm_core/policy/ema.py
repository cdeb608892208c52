"""Exponential moving average of the weights with the power warm-up of diffusion_policy / diffusers
``EMAModel`` (``use_ema_warmup``): decay = 1 - (1 + step / inv_gamma) ** -power, clamped to
[min_decay, max_decay], 0 for the first update."""

from __future__ import annotations

import torch
from torch import nn

from farm_core.policy.config import TrainConfig


class EMA:
    """Keeps ``shadow`` (a module of the same architecture) as the EMA of ``model``'s parameters.

    Buffers (normalisation statistics, position grids) are copied, not averaged.
    """

    def __init__(self, model: nn.Module, shadow: nn.Module, config: TrainConfig) -> None:
        self.model = model
        self.shadow = shadow
        self.power = config.ema_power
        self.inv_gamma = config.ema_inv_gamma
        self.min_decay = config.ema_min_decay
        self.max_decay = config.ema_max_decay
        self.update_after_step = config.ema_update_after_step
        self.optimization_step = 0
        self.decay = 0.0
        self.shadow.requires_grad_(False)
        self._pairs = [(s, p) for s, p in zip(shadow.parameters(), model.parameters(), strict=True)]

    def get_decay(self, optimization_step: int) -> float:
        step = max(0, optimization_step - self.update_after_step - 1)
        if step <= 0:
            return 0.0
        value = 1.0 - (1.0 + step / self.inv_gamma) ** -self.power
        return max(self.min_decay, min(value, self.max_decay))

    @torch.no_grad()
    def step(self) -> None:
        """One update after an optimiser step: ``shadow += (1 - decay) * (param - shadow)``."""
        self.optimization_step += 1
        self.decay = self.get_decay(self.optimization_step)
        shadows: list[torch.Tensor] = [s for s, _ in self._pairs]
        params = [p.detach() for _, p in self._pairs]
        torch._foreach_lerp_(shadows, params, 1.0 - self.decay)
        for sb, mb in zip(self.shadow.buffers(), self.model.buffers(), strict=True):
            sb.copy_(mb)
