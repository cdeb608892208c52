"""The 1D temporal convolutional U-Net with FiLM conditioning (Chi et al.; LeRobot's
``DiffusionConditionalUnet1d``).

Input ``(B, T, action_dim)`` noisy action trajectories, a diffusion timestep per batch element and a global
conditioning vector ``(B, global_cond_dim)``; output ``(B, T, action_dim)`` (predicted noise). Every residual
block gets FiLM scale and bias from ``Linear(Mish(cat(step_embedding, global_cond)))``.
"""

from __future__ import annotations

import itertools
import math

import torch
from torch import Tensor, nn

from farm_core.policy.config import PolicyConfig


class SinusoidalPosEmb(nn.Module):
    """Transformer-style sinusoidal embedding of the (integer or real) diffusion timestep: ``(B,) -> (B, dim)``."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.dim = dim

    def forward(self, x: Tensor) -> Tensor:
        half = self.dim // 2
        freq = torch.exp(torch.arange(half, device=x.device) * -(math.log(10000) / (half - 1)))
        emb = x.float().unsqueeze(-1) * freq.unsqueeze(0)
        return torch.cat((emb.sin(), emb.cos()), dim=-1)


#: input channels from which a stride-1 convolution runs as one matrix product (im2col + addmm): for the
#: U-Net's wide, short layers (1024-2048 channels, 8-16 steps) the CPU convolution kernels' backward pass
#: is 1.3-2.3x slower than the equivalent GEMM; below this width the convolution kernels are as fast
GEMM_MIN_IN_CHANNELS = 1024


class GemmConv1d(nn.Conv1d):
    """``nn.Conv1d`` (same parameters, state-dict keys and result up to float rounding) that computes wide
    stride-1 layers as ``addmm(bias, im2col(x), weight^T)``; other layers use the convolution kernels."""

    def forward(self, x: Tensor) -> Tensor:
        if (
            self.in_channels < GEMM_MIN_IN_CHANNELS
            or self.stride != (1,)
            or self.dilation != (1,)
            or self.groups != 1
            or self.padding_mode != "zeros"
            or isinstance(self.padding, str)
            or x.dim() != 3
        ):
            return super().forward(x)
        b, c, _ = x.shape
        k, pad = self.kernel_size[0], self.padding[0]
        xp = nn.functional.pad(x, (pad, pad)) if pad else x
        cols = xp.unfold(2, k, 1)  # (B, C, L_out, k)
        length = cols.shape[2]
        cols = cols.permute(0, 2, 1, 3).reshape(b * length, c * k)
        w = self.weight.reshape(self.out_channels, c * k)
        y = torch.addmm(self.bias, cols, w.t()) if self.bias is not None else cols @ w.t()
        return y.reshape(b, length, self.out_channels).permute(0, 2, 1)


class Conv1dBlock(nn.Sequential):
    """Conv1d -> GroupNorm -> Mish, length preserving."""

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int, n_groups: int) -> None:
        super().__init__(
            GemmConv1d(in_channels, out_channels, kernel_size, padding=kernel_size // 2),
            nn.GroupNorm(n_groups, out_channels),
            nn.Mish(),
        )


class ConditionalResidualBlock1d(nn.Module):
    """Two conv blocks with FiLM (scale and bias, or bias only) between them and a residual connection."""

    def __init__(
        self, in_channels: int, out_channels: int, cond_dim: int, kernel_size: int, n_groups: int, film_scale: bool
    ) -> None:
        super().__init__()
        self.film_scale = film_scale
        self.out_channels = out_channels
        self.conv1 = Conv1dBlock(in_channels, out_channels, kernel_size, n_groups)
        self.cond_encoder = nn.Sequential(nn.Mish(), nn.Linear(cond_dim, out_channels * (2 if film_scale else 1)))
        self.conv2 = Conv1dBlock(out_channels, out_channels, kernel_size, n_groups)
        self.residual_conv: nn.Module = (
            GemmConv1d(in_channels, out_channels, 1) if in_channels != out_channels else nn.Identity()
        )

    def forward(self, x: Tensor, cond: Tensor) -> Tensor:
        """``x (B, C_in, T)``, ``cond (B, cond_dim)`` -> ``(B, C_out, T)``."""
        out = self.conv1(x)
        emb = self.cond_encoder(cond).unsqueeze(-1)
        c = self.out_channels
        out = emb[:, :c] * out + emb[:, c:] if self.film_scale else out + emb
        out = self.conv2(out)
        return out + self.residual_conv(x)


class ConditionalUnet1d(nn.Module):
    """The denoising network. Down path halves T at every level but the last; the up path mirrors it."""

    def __init__(self, config: PolicyConfig) -> None:
        super().__init__()
        self.config = config
        e = config.diffusion_step_embed_dim
        self.diffusion_step_encoder = nn.Sequential(
            SinusoidalPosEmb(e), nn.Linear(e, e * 4), nn.Mish(), nn.Linear(e * 4, e)
        )
        cond_dim = e + config.global_cond_dim
        dims = (config.action_dim, *config.down_dims)
        in_out = list(itertools.pairwise(dims))
        kw = {
            "cond_dim": cond_dim,
            "kernel_size": config.kernel_size,
            "n_groups": config.n_groups,
            "film_scale": config.use_film_scale_modulation,
        }
        self.down_modules = nn.ModuleList()
        for i, (d_in, d_out) in enumerate(in_out):
            last = i == len(in_out) - 1
            self.down_modules.append(
                nn.ModuleList(
                    [
                        ConditionalResidualBlock1d(d_in, d_out, **kw),  # type: ignore[arg-type]
                        ConditionalResidualBlock1d(d_out, d_out, **kw),  # type: ignore[arg-type]
                        nn.Conv1d(d_out, d_out, 3, 2, 1) if not last else nn.Identity(),
                    ]
                )
            )
        mid = config.down_dims[-1]
        self.mid_modules = nn.ModuleList(
            [ConditionalResidualBlock1d(mid, mid, **kw), ConditionalResidualBlock1d(mid, mid, **kw)]  # type: ignore[arg-type]
        )
        self.up_modules = nn.ModuleList()
        for d_out, d_in in reversed(in_out[1:]):
            self.up_modules.append(
                nn.ModuleList(
                    [
                        ConditionalResidualBlock1d(d_in * 2, d_out, **kw),  # type: ignore[arg-type]
                        ConditionalResidualBlock1d(d_out, d_out, **kw),  # type: ignore[arg-type]
                        nn.ConvTranspose1d(d_out, d_out, 4, 2, 1),
                    ]
                )
            )
        d0 = config.down_dims[0]
        self.final_conv = nn.Sequential(
            Conv1dBlock(d0, d0, config.kernel_size, config.n_groups), nn.Conv1d(d0, config.action_dim, 1)
        )

    def forward(self, x: Tensor, timestep: Tensor, global_cond: Tensor) -> Tensor:
        """``x (B, T, A)``, ``timestep (B,)``, ``global_cond (B, G)`` -> ``(B, T, A)``."""
        h = x.transpose(1, 2)
        cond = torch.cat([self.diffusion_step_encoder(timestep), global_cond], dim=-1)
        skips: list[Tensor] = []
        for block in self.down_modules:
            res1: nn.Module = block[0]  # type: ignore[index]
            res2: nn.Module = block[1]  # type: ignore[index]
            h = res2(res1(h, cond), cond)
            skips.append(h)
            h = block[2](h)  # type: ignore[index]
        for res in self.mid_modules:
            h = res(h, cond)
        for block in self.up_modules:
            h = torch.cat([h, skips.pop()], dim=1)
            h = block[0](h, cond)  # type: ignore[index]
            h = block[2](block[1](h, cond))  # type: ignore[index]
        return self.final_conv(h).transpose(1, 2)
