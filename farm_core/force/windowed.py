"""The FEATS network computed only where its input differs from a constant background.

The sim-trained estimator's input stage (:class:`farm_core.force.preprocess.CellAlignedHighPass`) puts
all of a frame's content in the 52x132 centre of the 240x320 input and leaves the rest one constant grey.
Every unpadded 3x3 convolution maps a constant neighbourhood to a constant (per channel: ReLU(sum(w) c +
b)), and a max-pool of a constant is that constant, so each encoder feature map is constant except in a
window around the content that grows by the receptive field layer by layer. :class:`WindowedFeatsUNet`
computes each encoder layer only on that window, fills the rest with the propagated constant where a later
layer reads it, and runs the decoder as FEATS does. The result equals the full network's on such inputs up
to float rounding (the same products, summed in another order); the encoder's three full-resolution blocks
shrink to 10-20% of their area, and the network to 0.57 of its 1.23 G multiply-adds (47%).

It shares the parameters of the :class:`~farm_core.force.network.FeatsUNet` it wraps (state dict, training
gradients and checkpoints stay FEATS's) and is differentiable, so training runs on it too.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn
from torch.nn import functional

from farm_core.force.network import ENCODER_CHANNELS, INPUT_SIZE, FeatsUNet


@dataclass(frozen=True)
class Region:
    """Rows ``r0:r1`` and columns ``c0:c1`` (half-open) of a feature map, in that map's pixels."""

    r0: int
    r1: int
    c0: int
    c1: int

    @property
    def shape(self) -> tuple[int, int]:
        return self.r1 - self.r0, self.c1 - self.c0


def conv3x3_window(win: Region, full_hw: tuple[int, int]) -> tuple[Region, Region, tuple[int, int]]:
    """For an unpadded 3x3 conv on a map of ``full_hw`` whose non-constant part lies in ``win``: the output
    window (outputs whose 3x3 input touches ``win``), the input region that window reads, and the output
    map size."""
    H, W = full_hw
    out = Region(max(0, win.r0 - 2), min(H - 2, win.r1), max(0, win.c0 - 2), min(W - 2, win.c1))
    return out, Region(out.r0, out.r1 + 2, out.c0, out.c1 + 2), (H - 2, W - 2)


def pool2_window(win: Region, full_hw: tuple[int, int]) -> tuple[Region, Region, tuple[int, int]]:
    """The same for a 2x2 max-pool with stride 2 (floor: an odd last row or column is dropped)."""
    H, W = full_hw
    out = Region(win.r0 // 2, min(H // 2, -(-win.r1 // 2)), win.c0 // 2, min(W // 2, -(-win.c1 // 2)))
    return out, Region(2 * out.r0, 2 * out.r1, 2 * out.c0, 2 * out.c1), (H // 2, W // 2)


def pad_zero(s: torch.Tensor, win: Region, region: Region) -> torch.Tensor:
    """A shifted feature map (feature minus its background constant: zero outside ``win``) over
    ``region``: ``s`` (covering ``win``) zero-padded, or cropped, to it."""
    return functional.pad(s, (win.c0 - region.c0, region.c1 - win.c1, win.r0 - region.r0, region.r1 - win.r1))


def _const_sum(conv: nn.Conv2d, c: torch.Tensor) -> torch.Tensor:
    """What ``conv``'s weights add up to on an input that is ``c`` (C_in,) everywhere: (C_out,)."""
    return conv.weight.sum(dim=(2, 3)) @ c


def _shifted_conv_relu(conv: nn.Conv2d, s: torch.Tensor, c_in: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """ReLU(conv(s + c_in)) - c_out and c_out, for a shifted input ``s``: the constant moves into the bias,
    so the padding around the window is plain zero padding (which the backends fold into the conv)."""
    assert conv.bias is not None
    k = _const_sum(conv, c_in)
    c_out = torch.relu(k + conv.bias)
    z = functional.conv2d(s, conv.weight, conv.bias + k)
    return torch.relu(z) - c_out.view(1, -1, 1, 1), c_out


class WindowedFeatsUNet(nn.Module):
    """``model`` on N x 3 x 240 x 320 inputs that equal ``background`` (in network units, e.g. 128/255)
    outside ``content`` (input pixels); output N x 3 x 24 x 32 as ``model(x)`` gives on those inputs (up to
    float rounding, about 1e-6 of the output range).

    Inputs that differ outside ``content`` get a different (wrong) answer: use it only behind an input stage
    that guarantees the background (:attr:`CellAlignedHighPass.content_region`).
    """

    def __init__(self, model: FeatsUNet, content: Region, background: float, input_hw: tuple[int, int] = INPUT_SIZE):
        super().__init__()
        self.model = model
        self.background = float(background)
        self.input_hw = input_hw
        # a buffer, not a value made from the input, so that compiled graphs fold the constants' arithmetic
        self.register_buffer("input_background", torch.full((ENCODER_CHANNELS[0],), self.background), persistent=False)
        # the static plan, per encoder block: the input region conv1 reads and its output window, the same
        # for conv2 with the full output size, and the pool's input region and output window
        plan: list[tuple[Region, Region, Region, Region, tuple[int, int], Region | None, Region | None]] = []
        win, hw = content, input_hw
        n_blocks = len(model.encoder.enc_blocks)
        for i in range(n_blocks):
            w1, need1, hw = conv3x3_window(win, hw)
            w2, need2, hw = conv3x3_window(w1, hw)
            pool_win = pool_need = None
            if i < n_blocks - 1:
                pool_win, pool_need, next_hw = pool2_window(w2, hw)
            plan.append((need1, w1, need2, w2, hw, pool_need, pool_win))
            if pool_win is not None:
                win, hw = pool_win, next_hw
        self._plan = plan

    def encoder_windows(self) -> list[tuple[Region, tuple[int, int]]]:
        """Per encoder block: the window computed of its output and the output's full size."""
        return [(p[3], p[4]) for p in self._plan]

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        enc = self.model.encoder
        background = self.input_background
        assert isinstance(background, torch.Tensor)
        c = background.to(x.dtype)
        skips: list[tuple[torch.Tensor, Region, torch.Tensor, tuple[int, int]]] = []
        s: torch.Tensor | None = None  # the current map minus its background constant, on ``win``
        win = Region(0, 0, 0, 0)
        for i, block in enumerate(enc.enc_blocks):
            need1, w1, need2, w2, hw, pool_need, pool_win = self._plan[i]
            assert isinstance(block.conv1, nn.Conv2d) and isinstance(block.conv2, nn.Conv2d)
            if s is None:  # the input itself is there in full: read it, no shift or padding
                assert block.conv1.bias is not None
                c1 = torch.relu(_const_sum(block.conv1, c) + block.conv1.bias)
                h = torch.relu(block.conv1(x[..., need1.r0 : need1.r1, need1.c0 : need1.c1])) - c1.view(1, -1, 1, 1)
            else:
                h, c1 = _shifted_conv_relu(block.conv1, pad_zero(s, win, need1), c)
            h, c = _shifted_conv_relu(block.conv2, pad_zero(h, w1, need2), c1)
            skips.append((h, w2, c, hw))
            if pool_need is not None and pool_win is not None:
                # max commutes with subtracting a constant, so the shifted map pools as it is
                s, win = functional.max_pool2d(pad_zero(h, w2, pool_need), 2), pool_win
        dec = self.model.decoder
        h, w2, c, hw = skips[-1]
        y = pad_zero(h, w2, Region(0, hw[0], 0, hw[1])) + c.view(1, -1, 1, 1)
        for up, block, (sk, sw, sc, shw) in zip(dec.upconvs, dec.dec_blocks, skips[-2::-1], strict=False):
            y = up(y)
            th, tw = int(y.shape[-2]), int(y.shape[-1])
            top, left = round((shw[0] - th) / 2.0), round((shw[1] - tw) / 2.0)  # as network.center_crop
            skip = pad_zero(sk, sw, Region(top, top + th, left, left + tw)) + sc.view(1, -1, 1, 1)
            y = block(torch.cat([y, skip], dim=1))
        return functional.interpolate(self.model.head(y), self.model.out_sz)
