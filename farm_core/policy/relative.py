"""Relative action chunks: the policy denoises target positions as offsets from the current TCP position.

UMI's finding (Chi et al., 2024) for wrist-camera policies: a target expressed relative to the gripper is
what the wrist image shows (the grape is *this far* ahead of the fingers), while an absolute target needs
the image and the absolute pose combined, which a small network with few demonstrations learns poorly and
which invites copying its own pose forward. With ``PolicyConfig.relative_position_actions`` the policy's
inputs and outputs stay the dataset's features unchanged (absolute poses in the robot base frame); only
inside the policy are the action's ``x, y, z`` components replaced by ``action - state`` at the current
(last observed) step before normalisation, and added back after sampling.

The offsets' normalisation statistics (:data:`RELATIVE_ACTION`) come from the training windows
(:func:`relative_stats`) and travel with the checkpoint like every other statistic.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING

import numpy as np
import numpy.typing as npt
import torch
from torch import Tensor

from farm_core.datasets.schema import ACTION, STATE, Stats
from farm_core.errors import ConfigurationError, DataError

if TYPE_CHECKING:
    from farm_core.policy.config import PolicyConfig

#: the statistics key of the relative action representation (the action's, with offsets for x, y, z)
RELATIVE_ACTION = "action.relative"
#: the statistics key of the relative state (x, y, z of every observed step minus the current one)
RELATIVE_STATE = "observation.state.relative"
POSITION_NAMES = ("x", "y", "z")
#: windows per batch when the statistics are gathered from a source without vector access
_STATS_BATCH = 256


def position_indices(names: Sequence[str], what: str) -> list[int]:
    """Indices of x, y, z in a feature's component ``names`` (``what`` names the feature in the error)."""
    missing = [n for n in POSITION_NAMES if n not in names]
    if missing:
        raise ConfigurationError(f"relative_position_actions needs {', '.join(missing)} among the {what} components")
    return [list(names).index(n) for n in POSITION_NAMES]


class RelativePositions:
    """Absolute <-> relative positions of action chunks and observed states that both hold x, y, z."""

    def __init__(self, state_names: Sequence[str], action_names: Sequence[str]) -> None:
        self.state_idx = position_indices(state_names, "state")
        self.action_idx = position_indices(action_names, "action")

    def _current(self, state: Tensor) -> Tensor:
        """``(B, 1, 3)``: the position at the last observed step of ``state (B, n_obs, D)``."""
        return state[:, -1:, self.state_idx]

    def to_relative(self, action: Tensor, state: Tensor) -> Tensor:
        """``action (B, T, A)`` with x, y, z minus the current position (a new tensor)."""
        out = action.clone()
        out[..., self.action_idx] = action[..., self.action_idx] - self._current(state).to(action.dtype)
        return out

    def to_absolute(self, action: Tensor, state: Tensor) -> Tensor:
        """Inverse of :meth:`to_relative`."""
        out = action.clone()
        out[..., self.action_idx] = action[..., self.action_idx] + self._current(state).to(action.dtype)
        return out

    def state_to_relative(self, state: Tensor) -> Tensor:
        """``state (B, n_obs, D)`` with x, y, z of every step minus the current step's: the current position
        becomes 0 and the earlier steps hold the motion that led to it (UMI's relative proprioception)."""
        out = state.clone()
        out[..., self.state_idx] = state[..., self.state_idx] - self._current(state)
        return out


def _vector_windows(source: object) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    """``(state (N, n_obs, D), action (N, T, A))`` of every window of ``source``."""
    vectors = getattr(source, "vector_windows", None)
    if callable(vectors):
        state, action = vectors()
        return np.asarray(state, np.float64), np.asarray(action, np.float64)
    n = len(source)  # type: ignore[arg-type]
    states, actions = [], []
    for lo in range(0, n, _STATS_BATCH):
        items = [source[i] for i in range(lo, min(n, lo + _STATS_BATCH))]  # type: ignore[index]
        states.append(torch.stack([it[STATE] for it in items]).double().numpy())
        actions.append(torch.stack([it[ACTION] for it in items]).double().numpy())
    return np.concatenate(states), np.concatenate(actions)


def _stats(flat: npt.NDArray[np.float64]) -> Stats:
    return Stats(
        min=flat.min(axis=0).tolist(),
        max=flat.max(axis=0).tolist(),
        mean=flat.mean(axis=0).tolist(),
        std=flat.std(axis=0).tolist(),
    )


def relative_stats(source: object, state_names: Sequence[str], action_names: Sequence[str]) -> dict[str, Stats]:
    """:data:`RELATIVE_ACTION` and :data:`RELATIVE_STATE` statistics over every window of ``source``."""
    state, action = _vector_windows(source)
    if len(state) == 0:
        raise DataError("no windows to compute relative action statistics from")
    rel = RelativePositions(state_names, action_names)
    s, a = torch.from_numpy(state), torch.from_numpy(action)
    return {
        RELATIVE_ACTION: _stats(rel.to_relative(a, s).numpy().reshape(-1, action.shape[-1])),
        RELATIVE_STATE: _stats(rel.state_to_relative(s).numpy().reshape(-1, state.shape[-1])),
    }


def policy_stats(config: PolicyConfig, source: object) -> dict[str, Stats]:
    """The normalisation statistics a policy of ``config`` trains with on ``source`` (a
    :class:`~farm_core.policy.data.WindowSource`): the dataset's, plus :data:`RELATIVE_ACTION` and
    :data:`RELATIVE_STATE` over its windows when the policy uses relative positions."""
    stats = dict(source.stats)  # type: ignore[attr-defined]
    if config.relative_position_actions or config.relative_position_state:
        stats.update(relative_stats(source, config.state_names, config.action_names))
    return stats
