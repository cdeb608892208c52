"""The GEMM formulation of the U-Net's wide convolutions: the same function and gradients as nn.Conv1d."""

from __future__ import annotations

import pytest
import torch
from torch import nn

from farm_core.policy.unet import GEMM_MIN_IN_CHANNELS, GemmConv1d


@pytest.mark.parametrize(("kernel", "bias"), [(5, True), (1, True), (3, False)])
def test_gemm_conv_matches_conv1d_forward_and_backward(kernel: int, bias: bool) -> None:
    torch.manual_seed(0)
    c_in, c_out = GEMM_MIN_IN_CHANNELS, 48
    ref = nn.Conv1d(c_in, c_out, kernel, padding=kernel // 2, bias=bias).double()
    gem = GemmConv1d(c_in, c_out, kernel, padding=kernel // 2, bias=bias).double()
    gem.load_state_dict(ref.state_dict(), strict=True)  # same parameters and keys: checkpoints interchange
    x1 = torch.randn(3, c_in, 8, dtype=torch.float64, requires_grad=True)
    x2 = x1.detach().clone().requires_grad_(True)
    y1, y2 = ref(x1), gem(x2)
    assert y2.shape == y1.shape == (3, c_out, 8)
    torch.testing.assert_close(y2, y1, rtol=1e-10, atol=1e-10)
    g = torch.randn_like(y1)
    y1.backward(g)
    y2.backward(g)
    torch.testing.assert_close(x2.grad, x1.grad, rtol=1e-10, atol=1e-10)
    torch.testing.assert_close(gem.weight.grad, ref.weight.grad, rtol=1e-10, atol=1e-10)
    if bias:
        torch.testing.assert_close(gem.bias.grad, ref.bias.grad, rtol=1e-10, atol=1e-10)


def test_narrow_and_strided_layers_use_the_convolution_kernels() -> None:
    torch.manual_seed(1)
    narrow = GemmConv1d(16, 16, 5, padding=2)
    strided = GemmConv1d(GEMM_MIN_IN_CHANNELS, 8, 3, stride=2, padding=1)
    for layer, c in ((narrow, 16), (strided, GEMM_MIN_IN_CHANNELS)):
        x = torch.randn(2, c, 12)
        torch.testing.assert_close(
            layer(x), nn.functional.conv1d(x, layer.weight, layer.bias, layer.stride, layer.padding)
        )
