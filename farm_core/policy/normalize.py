"""Normalisation as in LeRobot's diffusion policy: min-max to [-1, 1] for state and action, mean/std for
images (per channel, images in [0, 1] units). The statistics come from the dataset and are stored as buffers
(so they travel inside the checkpoint's safetensors) and in the checkpoint JSON."""

from __future__ import annotations

from collections.abc import Mapping

import torch
from torch import Tensor, nn

from farm_core.datasets.schema import Stats
from farm_core.errors import DataError

#: guards against a zero range or zero std (LeRobot uses the same epsilon)
NORM_EPS = 1e-8


def _key(name: str) -> str:
    return name.replace(".", "__")


def widened_range(lo: Tensor, hi: Tensor, min_range: float) -> tuple[Tensor, Tensor]:
    """``(lo, hi)`` with every component narrower than ``min_range`` widened about its centre to
    ``min_range``: a component that is constant up to float noise (a top-down gripper's rotation entries,
    spanning 1e-6) then normalises to about 0 instead of spreading its noise over the whole [-1, 1]."""
    if min_range <= 0:
        return lo, hi
    mid = (lo + hi) / 2.0
    half = torch.clamp((hi - lo) / 2.0, min=min_range / 2.0)
    return mid - half, mid + half


class Normalizer(nn.Module):
    """Holds per-feature statistics; ``normalize``/``unnormalize`` broadcast over leading axes.

    Vectors: ``(..., D)`` min-max to [-1, 1], each component's range at least ``min_range`` (raw units;
    0 keeps the plain min-max); images: ``(..., C, H, W)`` with statistics per channel.
    """

    def __init__(
        self,
        stats: Mapping[str, Stats],
        image_features: tuple[str, ...],
        vector_features: tuple[str, ...],
        min_range: float = 0.0,
    ):
        super().__init__()
        self.image_features = tuple(image_features)
        self.vector_features = tuple(vector_features)
        for name in (*self.image_features, *self.vector_features):
            if name not in stats:
                raise DataError(f"dataset statistics lack feature '{name}': rebuild the dataset")
        for name in self.image_features:
            s = stats[name]
            mean = torch.tensor(s.mean, dtype=torch.float32).view(-1, 1, 1)
            std = torch.tensor(s.std, dtype=torch.float32).view(-1, 1, 1)
            self.register_buffer(f"{_key(name)}__mean", mean)
            self.register_buffer(f"{_key(name)}__std", std)
        for name in self.vector_features:
            s = stats[name]
            lo, hi = widened_range(
                torch.tensor(s.min, dtype=torch.float64), torch.tensor(s.max, dtype=torch.float64), min_range
            )
            self.register_buffer(f"{_key(name)}__min", lo.float())
            self.register_buffer(f"{_key(name)}__max", hi.float())

    def _buf(self, name: str, what: str) -> Tensor:
        b: Tensor = getattr(self, f"{_key(name)}__{what}")
        return b

    def normalize(self, name: str, x: Tensor) -> Tensor:
        if name in self.image_features:
            return (x - self._buf(name, "mean")) / (self._buf(name, "std") + NORM_EPS)
        lo, hi = self._buf(name, "min"), self._buf(name, "max")
        return (x - lo) / (hi - lo + NORM_EPS) * 2.0 - 1.0

    def unnormalize(self, name: str, x: Tensor) -> Tensor:
        if name in self.image_features:
            return x * (self._buf(name, "std") + NORM_EPS) + self._buf(name, "mean")
        lo, hi = self._buf(name, "min"), self._buf(name, "max")
        return (x + 1.0) / 2.0 * (hi - lo + NORM_EPS) + lo
