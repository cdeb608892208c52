"""The PyTorch training dataset: observation windows and action windows with padding at episode ends.

There is one sample per synchronised step ``t`` of every episode (as in LeRobot). With observation horizon
``To`` and action horizon ``Ta`` the sample holds

- every observation feature at steps ``t-To+1 .. t``; steps before the episode start repeat the episode's
  first step (diffusion_policy ``SequenceSampler`` with ``pad_before = To-1``);
- ``action`` at steps ``t+o .. t+o+Ta-1`` with ``o = action_offset`` (default ``-(To-1)``: the action window
  starts with the first observation, as diffusion_policy and LeRobot's diffusion policy do, so the action
  predicted for the current step is at index ``To-1``); steps after the episode end repeat its last action,
  steps before its start repeat its first action, and ``action_is_pad`` is True exactly at those steps.

Remember that the stored ``action`` at step t is the synchronised state of step t+1 (:mod:`schema`).

Shapes served for index i: images ``(To, 3, 96, 96)`` float32 in [0, 1] (from the stored HxWx3 uint8),
vectors ``(To, D)`` float32 raw (not normalised; ``.stats`` gives the statistics for a normaliser),
``action (Ta, D)`` float32 raw, ``action_is_pad (Ta,)`` bool.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import torch
from torch.utils.data import Dataset as TorchDataset

from farm_core.datasets.schema import ACTION, FeatureSpec, Stats
from farm_core.datasets.store import Dataset, open_dataset
from farm_core.errors import ConfigurationError


def window_indices(
    t: int, start: int, end: int, offset: int, length: int
) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.bool_]]:
    """Global indices ``t+offset .. t+offset+length-1`` clamped to ``[start, end)``, and the padding mask."""
    raw = np.arange(t + offset, t + offset + length, dtype=np.int64)
    pad = (raw < start) | (raw >= end)
    return np.clip(raw, start, end - 1), pad


class WindowDataset(TorchDataset[dict[str, torch.Tensor]]):
    """Windows over a FARM dataset store (see the module docstring for the exact semantics).

    ``in_memory`` loads every array once (fast random access for training); otherwise arrays are read from
    the store on each access.
    """

    def __init__(
        self,
        path: str | Path,
        obs_horizon: int = 2,
        action_horizon: int = 32,
        action_offset: int | None = None,
        in_memory: bool = True,
    ) -> None:
        if obs_horizon < 1 or action_horizon < 1:
            raise ConfigurationError("obs_horizon and action_horizon must be >= 1")
        self.store: Dataset = open_dataset(path)
        if ACTION not in self.store.features:
            raise ConfigurationError(f"dataset {self.store.path} has no '{ACTION}' feature")
        self.obs_horizon = obs_horizon
        self.action_horizon = action_horizon
        self.action_offset = -(obs_horizon - 1) if action_offset is None else action_offset
        self.obs_keys = [n for n in self.store.features if n != ACTION]
        self._arrays: dict[str, Any] = {
            n: (self.store.load(n) if in_memory else self.store.array(n)) for n in self.store.features
        }
        ends = self.store.episode_ends
        starts = self.store.episode_starts()
        n = self.store.n_steps
        self._ep_of_step = np.repeat(np.arange(len(ends)), ends - starts) if n else np.zeros(0, np.int64)
        self._starts = starts
        self._ends = ends

    @property
    def features(self) -> dict[str, FeatureSpec]:
        return self.store.features

    @property
    def stats(self) -> dict[str, Stats]:
        return self.store.stats

    @property
    def episode_ends(self) -> npt.NDArray[np.int64]:
        return self.store.episode_ends

    @property
    def variant(self) -> str:
        return self.store.variant

    def __len__(self) -> int:
        return int(self.store.n_steps)

    def _take(self, name: str, idx: npt.NDArray[np.int64]) -> npt.NDArray[Any]:
        arr = self._arrays[name]
        if isinstance(arr, np.ndarray):
            return arr[idx]
        lo, hi = int(idx.min()), int(idx.max()) + 1
        block = np.asarray(arr[lo:hi])
        return block[idx - lo]

    def __getitem__(self, index: int) -> dict[str, torch.Tensor]:
        if index < 0:
            index += len(self)
        if not 0 <= index < len(self):
            raise IndexError(f"index {index} out of range for {len(self)} samples")
        ep = int(self._ep_of_step[index])
        start, end = int(self._starts[ep]), int(self._ends[ep])
        out: dict[str, torch.Tensor] = {}
        obs_idx, _ = window_indices(index, start, end, -(self.obs_horizon - 1), self.obs_horizon)
        for name in self.obs_keys:
            spec = self.store.features[name]
            values = self._take(name, obs_idx)
            if spec.kind == "image":
                img = torch.from_numpy(np.ascontiguousarray(values)).permute(0, 3, 1, 2)
                out[name] = img.to(torch.float32).div_(255.0)
            else:
                out[name] = torch.from_numpy(values.astype(np.float32, copy=False))
        act_idx, act_pad = window_indices(index, start, end, self.action_offset, self.action_horizon)
        out[ACTION] = torch.from_numpy(self._take(ACTION, act_idx).astype(np.float32, copy=False))
        out["action_is_pad"] = torch.from_numpy(act_pad)
        return out
