"""The FEATS network: a U-Net of unpadded 3x3 conv blocks that maps a 240x320 GelSight Mini image to
3x24x32 normalised force grids.

The module tree (and so the state-dict keys) follows the FEATS reference implementation, so a checkpoint
trained there loads with ``strict=True``: ``encoder.enc_blocks.{i}.conv1/conv2``, ``decoder.upconvs.{i}``,
``decoder.dec_blocks.{i}.conv1/conv2``, ``head``.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import torch
from torch import nn
from torch.nn import functional

from farm_core.errors import DataError

#: encoder channels (input RGB first) and decoder channels of the FEATS model
ENCODER_CHANNELS: tuple[int, ...] = (3, 16, 32, 64, 128, 256)
DECODER_CHANNELS: tuple[int, ...] = (256, 128, 64, 32, 16)
NUM_OUTPUTS = 3
OUTPUT_SIZE: tuple[int, int] = (24, 32)
INPUT_SIZE: tuple[int, int] = (240, 320)
#: parameter count of the FEATS model with the channels above
FEATS_PARAMETER_COUNT = 1_941_139


class Block(nn.Module):
    """conv3x3 (unpadded) - ReLU - conv3x3 (unpadded) - ReLU; spatial size shrinks by 4."""

    def __init__(self, in_ch: int, out_ch: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(in_ch, out_ch, 3)
        self.relu = nn.ReLU()
        self.conv2 = nn.Conv2d(out_ch, out_ch, 3)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.relu(self.conv2(self.relu(self.conv1(x))))


class Encoder(nn.Module):
    """Blocks with 2x2 max-pool between them; returns every block's output (shallow first)."""

    def __init__(self, chs: Sequence[int] = ENCODER_CHANNELS) -> None:
        super().__init__()
        self.enc_blocks = nn.ModuleList([Block(chs[i], chs[i + 1]) for i in range(len(chs) - 1)])
        self.pool = nn.MaxPool2d(2)

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        feats: list[torch.Tensor] = []
        n = len(self.enc_blocks)
        for i, block in enumerate(self.enc_blocks):
            x = block(x)
            feats.append(x)
            if i < n - 1:  # the last pool's output is never used
                x = self.pool(x)
        return feats


def center_crop(x: torch.Tensor, h: int, w: int) -> torch.Tensor:
    """Crop NCHW ``x`` to h x w around its centre, offsets rounded like torchvision's CenterCrop."""
    H, W, h, w = int(x.shape[-2]), int(x.shape[-1]), int(h), int(w)  # plain ints also while tracing
    top = round((H - h) / 2.0)
    left = round((W - w) / 2.0)
    return x[..., top : top + h, left : left + w]


class Decoder(nn.Module):
    """ConvTranspose2d(k=2, s=2) up-sampling, concatenation with the centre-cropped skip, then a Block."""

    def __init__(self, chs: Sequence[int] = DECODER_CHANNELS) -> None:
        super().__init__()
        self.chs = tuple(chs)
        self.upconvs = nn.ModuleList([nn.ConvTranspose2d(chs[i], chs[i + 1], 2, 2) for i in range(len(chs) - 1)])
        self.dec_blocks = nn.ModuleList([Block(chs[i], chs[i + 1]) for i in range(len(chs) - 1)])

    def forward(self, x: torch.Tensor, skips: Sequence[torch.Tensor]) -> torch.Tensor:
        for up, block, skip in zip(self.upconvs, self.dec_blocks, skips, strict=False):
            x = up(x)
            x = torch.cat([x, center_crop(skip, x.shape[-2], x.shape[-1])], dim=1)
            x = block(x)
        return x


class FeatsUNet(nn.Module):
    """The FEATS U-Net.

    Input: N x 3 x 240 x 320 float RGB in [0, 1] (FEATS preprocessing, no mean/std). Output: N x 3 x 24 x 32
    normalised grids (channels shear x, shear y in [-1, 1]; normal z in [0, 1]); un-normalise with a
    :class:`farm_core.force.normalization.ForceNormalization`.
    """

    def __init__(
        self,
        enc_chs: Sequence[int] = ENCODER_CHANNELS,
        dec_chs: Sequence[int] = DECODER_CHANNELS,
        num_class: int = NUM_OUTPUTS,
        out_sz: tuple[int, int] = OUTPUT_SIZE,
    ) -> None:
        super().__init__()
        self.encoder = Encoder(enc_chs)
        self.decoder = Decoder(dec_chs)
        self.head = nn.Conv2d(dec_chs[-1], num_class, 1)
        self.out_sz = out_sz

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        feats = self.encoder(x)
        out = self.decoder(feats[-1], feats[-2::-1])
        out = self.head(out)
        return functional.interpolate(out, self.out_sz)  # nearest, as in FEATS


def head_map_size(input_hw: tuple[int, int] = INPUT_SIZE) -> tuple[int, int]:
    """Rows and columns of the head's map before the nearest resize to :data:`OUTPUT_SIZE`: every
    unpadded block takes 4 pixels, every pool halves (floor), every up-convolution doubles; 52x132 for the
    240x320 input, centred on it."""
    size = []
    for n in input_hw:
        blocks = len(ENCODER_CHANNELS) - 1
        for i in range(blocks):
            n -= 4
            if i < blocks - 1:
                n //= 2
        for _ in range(len(DECODER_CHANNELS) - 1):
            n = 2 * n - 4
        size.append(n)
    return size[0], size[1]


def sampled_head_indices(n_head: int, n_out: int) -> list[int]:
    """Which of ``n_head`` head-map rows (or columns) the nearest resize to ``n_out`` reads: output ``i``
    takes ``floor(i * n_head / n_out)`` (PyTorch's ``nearest``)."""
    return [int(i * n_head // n_out) for i in range(n_out)]


def parameter_count(model: nn.Module) -> int:
    """Number of parameters of ``model``."""
    return sum(p.numel() for p in model.parameters())


def expected_state_keys() -> dict[str, tuple[int, ...]]:
    """State-dict keys and shapes of the FEATS model."""
    return {k: tuple(v.shape) for k, v in FeatsUNet().state_dict().items()}


def check_state_dict(state: Mapping[str, torch.Tensor], source: str) -> None:
    """Raise :class:`DataError` naming missing, unexpected and mis-shaped keys if ``state`` is not a FEATS
    state dict with the layout of :class:`FeatsUNet`."""
    expected = expected_state_keys()
    missing = sorted(set(expected) - set(state))
    unexpected = sorted(set(state) - set(expected))
    shapes = [
        f"{k}: {tuple(state[k].shape)} (expected {expected[k]})"
        for k in sorted(set(expected) & set(state))
        if tuple(state[k].shape) != expected[k]
    ]
    if missing or unexpected or shapes:
        parts = []
        if missing:
            parts.append(f"missing keys {missing[:6]}{' ...' if len(missing) > 6 else ''}")
        if unexpected:
            parts.append(f"unexpected keys {unexpected[:6]}{' ...' if len(unexpected) > 6 else ''}")
        if shapes:
            parts.append(f"wrong shapes {shapes[:4]}")
        raise DataError(
            f"{source} is not a FEATS checkpoint ({'; '.join(parts)}); expected the FEATS U-Net layout "
            "encoder.enc_blocks.{0..4}.conv1/conv2, decoder.upconvs.{0..3}, decoder.dec_blocks.{0..3}.conv1/conv2, "
            f"head with channels {ENCODER_CHANNELS} / {DECODER_CHANNELS}"
        )
