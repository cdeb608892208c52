"""Fast CPU/GPU inference for :class:`~farm_core.policy.diffusion.DiffusionPolicy` with the same maths.

What makes it fast (batch-1 inference is bound by reading the U-Net's ~1 GB of fp32 weights 10 times):

- every U-Net convolution is an im2col + GEMM with weights packed once (transposed convolutions as one
  GEMM plus an overlap-add), so nothing is re-laid-out per call;
- ``precision``: ``"fp32"`` (oneDNN prepacked fp32), ``"fp16"`` (fbgemm fp16 weights with fp32 activations
  and accumulation: half the memory traffic, ~1e-3 relative error per layer), ``"int8"`` (dynamic int8 with
  per-channel weights: a quarter of the traffic, ~1e-2 error) or ``"bf16"`` (bf16 GEMMs). On CUDA, fp32 and
  bf16 use cuBLAS and fp16/int8 fall back to bf16;
- FiLM conditioning is split (Mish is elementwise, so ``Linear(Mish([t_emb, g]))`` = time part + observation
  part): the time part of every block is cached for the inference timesteps, the observation part is one
  matrix product per block per chunk;
- the vision encoders run once per chunk under ``inference_mode`` with channels-last tensors.

Build it after the weights are final (it copies them) and attach it with
``policy.set_fast_inference(FastSampler(policy))``.
"""

from __future__ import annotations

import warnings
from collections.abc import Mapping
from typing import Any, Literal

import torch
import torch.nn.functional as F  # noqa: N812
import torch.utils.mkldnn
from torch import Tensor, nn

from farm_core.datasets.schema import STATE
from farm_core.errors import ConfigurationError
from farm_core.policy.unet import ConditionalResidualBlock1d, Conv1dBlock

Precision = Literal["fp32", "fp16", "int8", "bf16"]
PRECISIONS: tuple[Precision, ...] = ("fp32", "fp16", "int8", "bf16")


def _quantized_ops_available() -> bool:
    return (
        hasattr(torch.ops.quantized, "linear_prepack_fp16") and "fbgemm" in torch.backends.quantized.supported_engines
    )


class _Gemm:
    """``y = x @ W.T + b`` for ``x (M, K)`` with ``W (N, K)`` packed once for the chosen precision."""

    def __init__(self, weight: Tensor, bias: Tensor | None, precision: Precision, device: torch.device) -> None:
        w = weight.detach().float().contiguous()
        b = bias.detach().float().contiguous() if bias is not None else None
        self.precision = precision
        self.out_features = int(w.shape[0])
        if device.type == "cuda" and precision in ("fp16", "int8"):
            precision = "bf16"
            self.precision = precision
        if precision == "fp16" and device.type == "cpu":
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                self.packed = torch.ops.quantized.linear_prepack_fp16(w, b)
        elif precision == "int8" and device.type == "cpu":
            scale = (w.abs().amax(dim=1) / 127.0).clamp_min(1e-12).double()
            zero = torch.zeros_like(scale, dtype=torch.int64)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                qw = torch.quantize_per_channel(w, scale, zero, 0, torch.qint8)
                self.packed = torch.ops.quantized.linear_prepack(qw, b)
        elif precision == "bf16":
            self.w = w.to(device, torch.bfloat16)
            self.b = b.to(device, torch.bfloat16) if b is not None else None
        elif device.type == "cpu":
            lin = nn.Linear(w.shape[1], w.shape[0], bias=b is not None)
            with torch.no_grad():
                lin.weight.copy_(w)
                if b is not None and lin.bias is not None:
                    lin.bias.copy_(b)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                self.mkldnn = torch.utils.mkldnn.MkldnnLinear(lin, torch.float32)
        else:
            self.w = w.to(device)
            self.b = b.to(device) if b is not None else None
        self.device = device

    def __call__(self, x: Tensor) -> Tensor:
        p = self.precision
        if self.device.type == "cpu" and p == "fp16":
            y: Tensor = torch.ops.quantized.linear_dynamic_fp16(x.contiguous(), self.packed)
            return y
        if self.device.type == "cpu" and p == "int8":
            y = torch.ops.quantized.linear_dynamic(x.contiguous(), self.packed, False)
            return y
        if p == "bf16":
            return F.linear(x.to(torch.bfloat16), self.w, self.b).float()
        if self.device.type == "cpu":
            y = self.mkldnn(x.contiguous())
            return y
        return F.linear(x, self.w, self.b)


class _Conv:
    """Conv1d on ``(B, T, C)`` activations as im2col + :class:`_Gemm`."""

    def __init__(self, conv: nn.Conv1d, precision: Precision, device: torch.device) -> None:
        w = conv.weight.detach()  # (Cout, Cin, k)
        self.k = int(w.shape[2])
        self.stride = int(conv.stride[0])
        pad = conv.padding
        self.pad = int(pad[0]) if isinstance(pad, tuple) else 0
        self.gemm = _Gemm(w.reshape(w.shape[0], -1), conv.bias, precision, device)

    def __call__(self, x: Tensor) -> Tensor:
        b = x.shape[0]
        if self.k == 1 and self.stride == 1:
            return self.gemm(x.reshape(-1, x.shape[2])).view(b, -1, self.gemm.out_features)
        if self.pad:
            x = F.pad(x, (0, 0, self.pad, self.pad))
        cols = x.unfold(1, self.k, self.stride)  # (B, T_out, C, k)
        t_out = cols.shape[1]
        y = self.gemm(cols.reshape(b * t_out, -1))
        return y.view(b, t_out, -1)


class _ConvTranspose:
    """ConvTranspose1d(C, C, 4, stride 2, padding 1) on ``(B, T, C)``: one GEMM and an overlap-add."""

    def __init__(self, conv: nn.ConvTranspose1d, precision: Precision, device: torch.device) -> None:
        w = conv.weight.detach()  # (Cin, Cout, k)
        if (w.shape[2], conv.stride[0], conv.padding[0]) != (4, 2, 1):
            raise ConfigurationError("the fast sampler supports ConvTranspose1d(k=4, stride=2, padding=1) only")
        self.cout = int(w.shape[1])
        self.gemm = _Gemm(w.permute(1, 2, 0).reshape(self.cout * 4, w.shape[0]), None, precision, device)
        assert conv.bias is not None
        self.bias = conv.bias.detach().float().to(device)

    def __call__(self, x: Tensor) -> Tensor:
        b, t, c = x.shape
        y = self.gemm(x.reshape(b * t, c)).view(b, t, self.cout, 4)
        even = y[..., 1].clone()
        even[:, 1:] += y[:, :-1, :, 3]
        odd = y[..., 2].clone()
        odd[:, :-1] += y[:, 1:, :, 0]
        out = torch.stack([even, odd], dim=2).reshape(b, 2 * t, self.cout)
        return out + self.bias


class _Block:
    """Conv1dBlock (conv, GroupNorm, Mish) on ``(B, T, C)``."""

    def __init__(self, block: Conv1dBlock, precision: Precision, device: torch.device) -> None:
        conv, gn = block[0], block[1]
        assert isinstance(conv, nn.Conv1d) and isinstance(gn, nn.GroupNorm)
        self.conv = _Conv(conv, precision, device)
        self.groups = gn.num_groups
        self.eps = gn.eps
        self.gn_w = gn.weight.detach().float().to(device)
        self.gn_b = gn.bias.detach().float().to(device)

    def __call__(self, x: Tensor) -> Tensor:
        y = self.conv(x).transpose(1, 2)
        y = F.group_norm(y, self.groups, self.gn_w, self.gn_b, self.eps)
        return F.mish(y).transpose(1, 2)


class _ResBlock:
    """FiLM residual block; FiLM embeddings come precomputed (``film (B, 2C)`` or ``(B, C)``)."""

    def __init__(self, block: ConditionalResidualBlock1d, precision: Precision, device: torch.device) -> None:
        self.conv1 = _Block(block.conv1, precision, device)
        self.conv2 = _Block(block.conv2, precision, device)
        self.residual = (
            _Conv(block.residual_conv, precision, device) if isinstance(block.residual_conv, nn.Conv1d) else None
        )
        self.film_scale = block.film_scale
        self.out_channels = block.out_channels
        lin = block.cond_encoder[1]
        assert isinstance(lin, nn.Linear)
        self.film_weight = lin.weight.detach().float().to(device)
        self.film_bias = lin.bias.detach().float().to(device)

    def __call__(self, x: Tensor, film: Tensor) -> Tensor:
        out = self.conv1(x)
        emb = film.unsqueeze(1)
        c = self.out_channels
        out = emb[..., :c] * out + emb[..., c:] if self.film_scale else out + emb
        out = self.conv2(out)
        return out + (self.residual(x) if self.residual is not None else x)


class FastSampler:
    """An optimised copy of a policy's inference path (vision encoders, FiLM, U-Net, DDIM/DDPM loop).

    ``sample(batch)`` takes a raw observation batch (as :meth:`DiffusionPolicy.observation_batch` makes it)
    and returns normalised trajectories ``(B, horizon, action_dim)`` like ``conditional_sample``.
    """

    def __init__(self, policy: Any, precision: Precision = "fp16", channels_last: bool = True) -> None:
        if precision not in PRECISIONS:
            raise ConfigurationError(f"unknown precision '{precision}' (expected one of {', '.join(PRECISIONS)})")
        device = policy.device
        if device.type == "cpu" and precision in ("fp16", "int8") and not _quantized_ops_available():
            raise ConfigurationError(f"precision '{precision}' needs torch's fbgemm quantized ops: use fp32 or bf16")
        self.policy = policy
        self.precision = precision
        self.device = device
        self.config = policy.config
        unet = policy.unet
        self.down = [
            (_ResBlock(r1, precision, device), _ResBlock(r2, precision, device), _down(d, precision, device))
            for r1, r2, d in unet.down_modules
        ]
        self.mid = [_ResBlock(r, precision, device) for r in unet.mid_modules]
        self.up = [
            (_ResBlock(r1, precision, device), _ResBlock(r2, precision, device), _ConvTranspose(u, precision, device))
            for r1, r2, u in unet.up_modules
        ]
        final_block, final_conv = unet.final_conv[0], unet.final_conv[1]
        self.final_block = _Block(final_block, precision, device)
        self.final_conv = _Conv(final_conv, "fp32", device)
        self.blocks: list[_ResBlock] = [b for lvl in self.down for b in lvl[:2]] + self.mid
        self.blocks += [b for lvl in self.up for b in lvl[:2]]
        self.channels_last = channels_last
        self._time_cache: dict[tuple[int, ...], list[Tensor]] = {}
        self.step_encoder = unet.diffusion_step_encoder
        self.embed_dim = self.config.diffusion_step_embed_dim
        self.encoders = list(policy.rgb_encoders)
        if channels_last:
            for enc in self.encoders:
                enc.use_channels_last()

    @torch.inference_mode()
    def _time_film(self, timesteps: tuple[int, ...]) -> list[Tensor]:
        """Per block ``(n_steps, C_film)``: the timestep part of every FiLM linear layer plus its bias."""
        if timesteps not in self._time_cache:
            ts = torch.tensor(timesteps, dtype=torch.long, device=self.device)
            temb = F.mish(self.step_encoder(ts).float())
            e = self.embed_dim
            self._time_cache[timesteps] = [F.linear(temb, b.film_weight[:, :e], b.film_bias) for b in self.blocks]
        return self._time_cache[timesteps]

    @torch.inference_mode()
    def global_conditioning(self, batch: Mapping[str, Tensor]) -> Tensor:
        """``(B, global_cond_dim)`` from a raw batch (normalisation and centre crop as in eval mode)."""
        p = self.policy
        cfg = self.config
        state = p.normalized_state(batch[STATE])
        b, s = state.shape[:2]
        parts = [state]
        for name, enc in zip(cfg.image_features, self.encoders, strict=True):
            img = p.normalizer.normalize(name, batch[name]).reshape(b * s, *batch[name].shape[2:])
            img = enc.crop(img)
            if self.channels_last:
                img = img.contiguous(memory_format=torch.channels_last)
            parts.append(enc.encode_cropped(img).reshape(b, s, -1))
        return torch.cat(parts, dim=-1).flatten(start_dim=1)

    def unet(self, x: Tensor, films: list[Tensor]) -> Tensor:
        """One denoising evaluation: ``x (B, T, A)`` and per-block FiLM ``(B, C_film)`` -> ``(B, T, A)``."""
        it = iter(films)
        h = x.float()
        skips: list[Tensor] = []
        for r1, r2, down in self.down:
            h = r2(r1(h, next(it)), next(it))
            skips.append(h)
            h = down(h) if down is not None else h
        for r in self.mid:
            h = r(h, next(it))
        for r1, r2, up in self.up:
            h = torch.cat([h, skips.pop()], dim=2)
            h = up(r2(r1(h, next(it)), next(it)))
        return self.final_conv(self.final_block(h))

    @torch.inference_mode()
    def sample(
        self, batch: Mapping[str, Tensor], noise: Tensor | None = None, generator: torch.Generator | None = None
    ) -> Tensor:
        p = self.policy
        gcond = self.global_conditioning(batch)
        sample = noise.to(self.device).float() if noise is not None else p.initial_noise(gcond.shape[0], generator)
        sched = p.inference_scheduler
        sched.set_timesteps(self.config.num_inference_steps)
        timesteps = tuple(int(t) for t in sched.timesteps)
        time_film = self._time_film(timesteps)
        e = self.embed_dim
        g = F.mish(gcond)
        obs_film = [F.linear(g, b.film_weight[:, e:]) for b in self.blocks]
        for i, t in enumerate(timesteps):
            films = [tf[i] + of for tf, of in zip(time_film, obs_film, strict=True)]
            eps = self.unet(sample, films)
            sample = sched.step(eps, t, sample, generator=generator).prev_sample
        return sample


def _down(module: nn.Module, precision: Precision, device: torch.device) -> _Conv | None:
    return _Conv(module, precision, device) if isinstance(module, nn.Conv1d) else None
