"""Image encoders: ResNet-18 (random init, GroupNorm) + spatial softmax, as in LeRobot's diffusion policy.

Each encoder maps normalised images ``(B, C, H, W)`` to ``(B, 2 * num_keypoints)`` features: crop (random
in training, centre at inference), backbone without its pooling and classifier, spatial softmax keypoints,
a linear layer and ReLU.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
import torchvision
from torch import Tensor, nn

from farm_core.policy.config import PolicyConfig


class SpatialSoftmax(nn.Module):
    """Expected 2D keypoint positions (x, y in [-1, 1]) of ``num_kp`` learned 1x1-conv attention maps."""

    def __init__(self, in_channels: int, height: int, width: int, num_kp: int) -> None:
        super().__init__()
        self.height, self.width, self.num_kp = height, width, num_kp
        self.nets = nn.Conv2d(in_channels, num_kp, kernel_size=1)
        ys, xs = torch.meshgrid(torch.linspace(-1.0, 1.0, height), torch.linspace(-1.0, 1.0, width), indexing="ij")
        self.pos_grid: Tensor
        self.register_buffer("pos_grid", torch.stack([xs.reshape(-1), ys.reshape(-1)], dim=1))

    def forward(self, features: Tensor) -> Tensor:
        """``(B, C, H, W)`` -> ``(B, num_kp, 2)``."""
        f = self.nets(features).reshape(-1, self.height * self.width)
        attention = torch.softmax(f, dim=-1)
        return (attention @ self.pos_grid).view(-1, self.num_kp, 2)


def _replace_batchnorm(module: nn.Module) -> None:
    for name, child in module.named_children():
        if isinstance(child, nn.BatchNorm2d):
            setattr(module, name, nn.GroupNorm(child.num_features // 16, child.num_features))
        else:
            _replace_batchnorm(child)


def _resnet18_backbone(use_group_norm: bool) -> nn.Module:
    net = torchvision.models.resnet18(weights=None)
    backbone = nn.Sequential(*list(net.children())[:-2])
    if use_group_norm:
        _replace_batchnorm(backbone)
    return backbone


def _tiny_backbone(in_channels: int, channels: tuple[int, ...], strides: tuple[int, ...]) -> nn.Module:
    layers: list[nn.Module] = []
    c = in_channels
    for out, stride in zip(channels, strides, strict=True):
        layers += [nn.Conv2d(c, out, 3, stride=stride, padding=1), nn.GroupNorm(max(1, out // 8), out), nn.ReLU()]
        c = out
    return nn.Sequential(*layers)


def random_crop(x: Tensor, size: tuple[int, int], generator: torch.Generator | None = None) -> Tensor:
    """An independent random ``size`` crop of each image of ``(B, C, H, W)`` (robomimic's CropRandomizer)."""
    b, _, h, w = x.shape
    ch, cw = size
    if (ch, cw) == (h, w):
        return x
    oy = torch.randint(0, h - ch + 1, (b,), generator=generator).tolist()
    ox = torch.randint(0, w - cw + 1, (b,), generator=generator).tolist()
    return torch.stack([x[i, :, y : y + ch, xx : xx + cw] for i, (y, xx) in enumerate(zip(oy, ox, strict=True))])


def center_crop(x: Tensor, size: tuple[int, int]) -> Tensor:
    """The centre ``size`` crop of ``(..., H, W)`` (torchvision CenterCrop rounding)."""
    h, w = x.shape[-2:]
    ch, cw = size
    top = round((h - ch) / 2.0)
    left = round((w - cw) / 2.0)
    return x[..., top : top + ch, left : left + cw]


class RgbEncoder(nn.Module):
    """One image input's encoder: ``(B, C, H, W)`` normalised -> ``(B, 2 * num_keypoints)``."""

    def __init__(self, config: PolicyConfig) -> None:
        super().__init__()
        self.crop_shape = config.crop_shape
        self.crop_is_random = config.crop_is_random
        c = config.image_shape[0]
        if config.vision_backbone == "resnet18":
            self.backbone = _resnet18_backbone(config.use_group_norm)
        else:
            self.backbone = _tiny_backbone(
                c, config.tiny_channels, config.tiny_strides or (2,) * len(config.tiny_channels)
            )
        with torch.no_grad():
            fmap = self.backbone(torch.zeros(1, c, *config.crop_shape)).shape[1:]
        self.pool = SpatialSoftmax(int(fmap[0]), int(fmap[1]), int(fmap[2]), config.spatial_softmax_num_keypoints)
        self.feature_dim = config.image_feature_dim
        self.out = nn.Linear(config.spatial_softmax_num_keypoints * 2, self.feature_dim)
        self.crop_generator: torch.Generator | None = None
        self.channels_last = False

    def crop(self, x: Tensor) -> Tensor:
        if self.training and self.crop_is_random:
            return random_crop(x, self.crop_shape, self.crop_generator)
        return center_crop(x, self.crop_shape)

    def encode_cropped(self, x: Tensor, backbone: Callable[[Tensor], Tensor] | None = None) -> Tensor:
        """Features of already cropped images (``backbone`` may be an optimised copy of ``self.backbone``)."""
        fmap = (backbone or self.backbone)(x)
        return torch.relu(self.out(torch.flatten(self.pool(fmap.float()), start_dim=1)))

    def forward(self, x: Tensor) -> Tensor:
        x = self.crop(x)
        if self.channels_last:
            x = x.contiguous(memory_format=torch.channels_last)
        return self.encode_cropped(x)

    def use_channels_last(self) -> None:
        """NHWC layout for the backbone (oneDNN/cuDNN convolutions run without re-layouts)."""
        self.backbone.to(memory_format=torch.channels_last)
        self.channels_last = True
