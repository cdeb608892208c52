"""What the trainer needs from a dataset, and a synthetic dataset generator for tests and benchmarks.

:class:`WindowSource` is the interface of :class:`farm_core.datasets.training.WindowDataset`: one item per
index ``{feature: tensor}`` with images ``(n_obs, 3, 96, 96)`` float32 in [0, 1], ``observation.state
(n_obs, D)`` raw, ``action (horizon, A)`` raw, ``action_is_pad (horizon,)`` bool; plus ``features``,
``stats`` and ``variant``.

:func:`synthetic_episodes` makes smooth, learnable episodes of any variant (images whose content follows the
pose and the force) so the whole path - store, windows, training, checkpoints - runs without a recording.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import numpy as np
import numpy.typing as npt
import torch

from farm_core.datasets.schema import (
    ACTION,
    ACTION_NAMES,
    FORCE_IMAGE,
    IMAGE,
    IMAGE_SIZE,
    STATE,
    STATE_NAMES,
    TACTILE_IMAGE,
    FeatureSpec,
    Stats,
    check_variant,
    variant_schema,
)

#: grip width (m) below which the synthetic vision-only gripper counts as closed
SYNTH_CLOSED_WIDTH_M = 0.04


class WindowSource(Protocol):
    """A map-style dataset of observation/action windows (see the module docstring)."""

    def __len__(self) -> int: ...

    def __getitem__(self, index: int) -> dict[str, torch.Tensor]: ...

    @property
    def features(self) -> dict[str, FeatureSpec]: ...

    @property
    def stats(self) -> dict[str, Stats]: ...

    @property
    def variant(self) -> str: ...


@runtime_checkable
class BatchedWindowSource(WindowSource, Protocol):
    """A :class:`WindowSource` that also serves whole batches: ``get_batch(indices)`` equals the default
    collate of its items at ``indices``."""

    def get_batch(self, indices: Sequence[int]) -> dict[str, torch.Tensor]: ...


def _components(t_s: npt.NDArray[np.float64], rng: np.random.Generator) -> dict[str, npt.NDArray[np.float64]]:
    """Smooth per-step components: position (m), a rotation about z, width (m), normal force (N, <= 0)."""
    phase = rng.uniform(0, 2 * np.pi, size=4)
    amp = rng.uniform(0.03, 0.08, size=3)
    yaw = 0.5 * np.sin(0.7 * t_s + phase[3])
    squeeze = np.clip(np.sin(0.9 * t_s + phase[0]), 0.0, None)
    comps: dict[str, npt.NDArray[np.float64]] = {
        "x": 0.4 + amp[0] * np.sin(1.1 * t_s + phase[0]),
        "y": amp[1] * np.sin(0.8 * t_s + phase[1]),
        "z": 0.2 + amp[2] * np.sin(0.6 * t_s + phase[2]),
        "r00": np.cos(yaw),
        "r10": np.sin(yaw),
        "r20": np.zeros_like(t_s),
        "r01": -np.sin(yaw),
        "r11": np.cos(yaw),
        "r21": np.zeros_like(t_s),
        "width": 0.08 - 0.05 * squeeze,
        "force_z": -8.0 * squeeze,
    }
    comps["gripper_closed"] = (comps["width"] < SYNTH_CLOSED_WIDTH_M).astype(np.float64)
    return comps


def _image(x: float, y: float, value: float, colour: tuple[int, int, int]) -> npt.NDArray[np.uint8]:
    img = np.full((IMAGE_SIZE, IMAGE_SIZE, 3), 30, np.uint8)
    cy = int(np.clip(48 + y * 400, 8, 88))
    cx = int(np.clip(48 + (x - 0.4) * 400, 8, 88))
    r = int(6 + 10 * value)
    yy, xx = np.ogrid[:IMAGE_SIZE, :IMAGE_SIZE]
    img[(yy - cy) ** 2 + (xx - cx) ** 2 <= r * r] = colour
    return img


def synthetic_episodes(
    variant: str, n_episodes: int = 2, steps: int = 40, seed: int = 0, dt_s: float = 0.04
) -> list[dict[str, npt.NDArray[Any]]]:
    """``n_episodes`` episodes ``{feature: (steps, ...)}`` of ``variant`` (action at t = state at t+1)."""
    v = check_variant(variant)
    rng = np.random.default_rng(seed)
    schema = variant_schema(v)
    episodes = []
    for _ in range(n_episodes):
        t_s = np.arange(steps + 1, dtype=np.float64) * dt_s
        c = _components(t_s, rng)
        state = np.stack([c[n] for n in STATE_NAMES[v]], axis=1).astype(np.float32)
        action_full = np.stack([c[n] for n in ACTION_NAMES[v]], axis=1).astype(np.float32)
        ep: dict[str, npt.NDArray[Any]] = {STATE: state[:steps], ACTION: action_full[1 : steps + 1]}
        squeeze = -c["force_z"] / 8.0
        for name in schema.features:
            if name == IMAGE:
                ep[name] = np.stack([_image(c["x"][i], c["y"][i], 0.2, (200, 60, 60)) for i in range(steps)])
            elif name == FORCE_IMAGE:
                ep[name] = np.stack([_image(0.4, 0.0, squeeze[i], (60, 200, 90)) for i in range(steps)])
            elif name == TACTILE_IMAGE:
                ep[name] = np.stack([_image(0.4, 0.0, squeeze[i], (180, 180, 220)) for i in range(steps)])
        episodes.append(ep)
    return episodes


def write_synthetic_dataset(
    path: str | Path, variant: str, n_episodes: int = 2, steps: int = 40, seed: int = 0, overwrite: bool = True
) -> Path:
    """Write :func:`synthetic_episodes` as a real dataset store (``farm_core.datasets.store``); returns ``path``."""
    from farm_core.datasets.store import write_dataset

    schema = variant_schema(variant)
    write_dataset(
        path,
        variant,
        schema.features,
        synthetic_episodes(variant, n_episodes, steps, seed),
        task="synthetic",
        sync={"source": "farm_core.policy.data.synthetic_episodes"},
        overwrite=overwrite,
    )
    return Path(path)


class TensorWindowDataset:
    """A tensor-backed :class:`WindowSource` of random windows of ``variant`` (benchmarks, no disk).

    Items have exactly the shapes :class:`farm_core.datasets.training.WindowDataset` serves.
    """

    def __init__(self, variant: str, n_samples: int = 64, n_obs_steps: int = 2, horizon: int = 32, seed: int = 0):
        v = check_variant(variant)
        self._variant = v
        self._features = dict(variant_schema(v).features)
        g = torch.Generator().manual_seed(seed)
        self._data: dict[str, torch.Tensor] = {}
        for name, spec in self._features.items():
            if spec.kind == "image":
                h, w, c = spec.shape
                self._data[name] = torch.rand((n_samples, n_obs_steps, c, h, w), generator=g)
            elif name == ACTION:
                self._data[name] = torch.rand((n_samples, horizon, spec.shape[0]), generator=g) * 2 - 1
            else:
                self._data[name] = torch.rand((n_samples, n_obs_steps, spec.shape[0]), generator=g) * 2 - 1
        self._data["action_is_pad"] = torch.zeros((n_samples, horizon), dtype=torch.bool)
        self._stats = {}
        for name, spec in self._features.items():
            d = int(spec.shape[-1])
            if spec.kind == "image":
                self._stats[name] = Stats(min=[0.0] * d, max=[1.0] * d, mean=[0.5] * d, std=[0.29] * d)
            else:
                self._stats[name] = Stats(min=[-1.0] * d, max=[1.0] * d, mean=[0.0] * d, std=[0.58] * d)

    def __len__(self) -> int:
        return int(self._data[ACTION].shape[0])

    def __getitem__(self, index: int) -> dict[str, torch.Tensor]:
        return {k: v[index] for k, v in self._data.items()}

    def batch(self, batch_size: int) -> dict[str, torch.Tensor]:
        """The first ``batch_size`` items stacked (repeating when the dataset is smaller)."""
        idx = torch.arange(batch_size) % len(self)
        return {k: v[idx] for k, v in self._data.items()}

    @property
    def features(self) -> dict[str, FeatureSpec]:
        return self._features

    @property
    def stats(self) -> dict[str, Stats]:
        return self._stats

    @property
    def variant(self) -> str:
        return self._variant
