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

import logging
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import torch
from torch.utils.data import Dataset as TorchDataset

from farm_core.datasets.schema import ACTION, STATE, FeatureSpec, Stats
from farm_core.datasets.store import DatasetStore, open_dataset
from farm_core.errors import ConfigurationError

log = logging.getLogger(__name__)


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
    the store on each access. ``episodes`` restricts the samples to those episode indices (a held-out split);
    windows never cross an episode's bounds either way, and ``stats`` stay the whole store's.
    """

    def __init__(
        self,
        path: str | Path,
        obs_horizon: int = 2,
        action_horizon: int = 32,
        action_offset: int | None = None,
        in_memory: bool = True,
        episodes: Sequence[int] | None = None,
    ) -> None:
        if obs_horizon < 1 or action_horizon < 1:
            raise ConfigurationError("obs_horizon and action_horizon must be >= 1")
        self.store: DatasetStore = open_dataset(path)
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
        self._index: npt.NDArray[np.int64] | None = None
        if episodes is not None:
            chosen = sorted(set(int(e) for e in episodes))
            bad = [e for e in chosen if not 0 <= e < len(ends)]
            if bad:
                raise ConfigurationError(f"episodes {bad} are not in the dataset ({len(ends)} episodes)")
            parts = [np.arange(starts[e], ends[e], dtype=np.int64) for e in chosen]
            self._index = np.concatenate(parts) if parts else np.zeros(0, np.int64)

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
        return int(self.store.n_steps) if self._index is None else len(self._index)

    def sample_episode_lengths(self) -> list[int]:
        """The steps of each episode the samples come from, in sample order (samples run episode by
        episode, step by step)."""
        chosen = np.unique(self._ep_of_step if self._index is None else self._ep_of_step[self._index])
        return [int(self._ends[e] - self._starts[e]) for e in chosen]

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
        if self._index is not None:
            index = int(self._index[index])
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

    def get_batch(self, indices: Sequence[int]) -> dict[str, torch.Tensor]:
        """The items at ``indices`` stacked, exactly as ``default_collate([self[i] for i in indices])`` but in
        one gather per feature (the training loop's data path: no per-item tensors, one uint8 -> float
        conversion per image feature)."""
        idx = np.asarray(indices, dtype=np.int64).reshape(-1)
        n = len(self)
        if idx.size and (idx.min() < -n or idx.max() >= n):
            raise IndexError(f"indices out of range for {n} samples")
        idx = np.where(idx < 0, idx + n, idx)
        obs_idx, act_idx, act_pad = self._window_rows(idx)
        out: dict[str, torch.Tensor] = {}
        for name in self.obs_keys:
            values = self._gather(name, obs_idx)
            if self.store.features[name].kind == "image":
                out[name] = torch.from_numpy(values).permute(0, 1, 4, 2, 3).to(torch.float32).div_(255.0)
            else:
                out[name] = torch.from_numpy(values.astype(np.float32, copy=False))
        out[ACTION] = torch.from_numpy(self._gather(ACTION, act_idx).astype(np.float32, copy=False))
        out["action_is_pad"] = torch.from_numpy(act_pad)
        return out

    def vector_windows(self) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.float32]]:
        """``(state (N, obs_horizon, D), action (N, action_horizon, A))`` of every window, as ``get_batch``
        serves them but without the images (for statistics over the training windows)."""
        obs_idx, act_idx, _ = self._window_rows(np.arange(len(self), dtype=np.int64))
        state = self._gather(STATE, obs_idx).astype(np.float32, copy=False)
        return state, self._gather(ACTION, act_idx).astype(np.float32, copy=False)

    def _window_rows(
        self, idx: npt.NDArray[np.int64]
    ) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.int64], npt.NDArray[np.bool_]]:
        """For sample indices ``idx (N,)`` (non-negative, into this split): the store rows of each window's
        observations ``(N, obs_horizon)`` and actions ``(N, action_horizon)``, clamped to its episode, and
        the actions' padding mask."""
        if self._index is not None:
            idx = self._index[idx]
        ep = self._ep_of_step[idx]
        start, end = self._starts[ep][:, None], self._ends[ep][:, None]
        obs_raw = idx[:, None] + np.arange(-(self.obs_horizon - 1), 1, dtype=np.int64)
        act_raw = idx[:, None] + self.action_offset + np.arange(self.action_horizon, dtype=np.int64)
        pad = (act_raw < start) | (act_raw >= end)
        return np.clip(obs_raw, start, end - 1), np.clip(act_raw, start, end - 1), pad

    def _gather(self, name: str, idx: npt.NDArray[np.int64]) -> npt.NDArray[Any]:
        """``array[idx]`` for an index array of any shape (in memory: one fancy index; on disk: per row)."""
        arr = self._arrays[name]
        if isinstance(arr, np.ndarray):
            return np.ascontiguousarray(arr[idx])
        return np.stack([self._take(name, row) for row in idx])


def split_windows(
    path: str | Path, obs_horizon: int, action_horizon: int, val_episodes: int
) -> tuple[WindowDataset, WindowDataset | None]:
    """Training windows of every episode but the last ``val_episodes``, and held-out windows of those.

    A dataset with no more episodes than ``val_episodes`` holds none out (every episode trains, and the
    second value is None), as does ``val_episodes = 0``.
    """
    store = open_dataset(path)
    n = store.n_episodes
    if val_episodes <= 0 or n <= val_episodes:
        if val_episodes > 0:
            log.warning("the dataset has %d episodes, too few to hold %d out: no held-out chunk error", n, val_episodes)
        return WindowDataset(path, obs_horizon, action_horizon), None
    train = WindowDataset(path, obs_horizon, action_horizon, episodes=range(n - val_episodes))
    val = WindowDataset(path, obs_horizon, action_horizon, episodes=range(n - val_episodes, n))
    return train, val
