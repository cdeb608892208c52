"""Image following: how much of what its images show a policy acts on (a held-out diagnostic).

A visuomotor policy that predicts its chunks from the proprioception alone can reach a small held-out chunk
error, because most of a demonstration follows from where the arm is and how it moves, and still fail every
rollout, because where the object is shows only in the images. For pairs of held-out episodes ``a`` and
``b`` at the same step, the policy predicts ``a``'s executed chunk twice: with ``a``'s images and with
``b``'s, ``a``'s state both times. The demonstrations say how ``b``'s chunk ends relative to its own
position compared with ``a``'s. Image following is the least-squares slope, through the origin, of the
predicted change on that implied change (TCP ``x`` and ``y``): 1 when the policy goes where the other
images show, 0 when it ignores its images.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import torch

from farm_core.datasets.schema import ACTION, STATE
from farm_core.policy.data import WindowSource
from farm_core.policy.diffusion import DiffusionPolicy
from farm_core.policy.relative import position_indices
from farm_core.policy.validation import position_columns

#: held-out episodes paired with each other (each ordered pair is one comparison per step)
MAX_EPISODES = 4
#: steps of each episode compared, spread over the part every held-out episode has
N_STEPS = 12


@dataclass(frozen=True)
class ImageFollowing:
    """The slope (1: follows the images, 0: ignores them), the mean size of the implied change (mm) and the
    number of comparisons."""

    slope: float
    implied_mm: float
    n_pairs: int

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def _sample_index(lengths: Sequence[int], episode: int, step: int) -> int:
    return int(sum(lengths[:episode])) + step


def _compare_steps(lengths: Sequence[int], n_obs: int, n_action: int, n_steps: int) -> list[int]:
    """Steps every episode has with its whole executed chunk inside it."""
    last = min(lengths) - n_action
    if last < n_obs:
        return []
    return sorted({int(s) for s in np.linspace(n_obs, last, min(n_steps, last - n_obs + 1))})


def _relative_ends(policy: DiffusionPolicy, items: list[dict[str, torch.Tensor]], cols: list[int]) -> np.ndarray:
    """The predicted executed chunk's last x, y relative to each item's current position ``(N, 2)`` (m)."""
    cfg = policy.config
    batch = {k: torch.stack([it[k] for it in items]).to(policy.device) for k in items[0]}
    noise = torch.zeros(len(items), cfg.horizon, cfg.action_dim, device=policy.device)
    pred = policy.generate_actions(batch, noise=noise).float().cpu().numpy()
    here = _state_xy(policy, batch)
    return np.asarray(pred[:, -1, cols[:2]] - here)


def _state_xy(policy: DiffusionPolicy, batch: dict[str, torch.Tensor]) -> np.ndarray:
    """The last observed x, y of each row ``(N, 2)`` (m)."""
    xy = position_indices(policy.config.state_names, "state")[:2]
    return np.asarray(batch[STATE][:, -1, xy].float().cpu().numpy())


def _demo_relative_end(policy: DiffusionPolicy, item: dict[str, torch.Tensor], cols: list[int]) -> np.ndarray:
    cfg = policy.config
    end = cfg.n_obs_steps - 1 + cfg.n_action_steps - 1
    demo = item[ACTION][end, cols[:2]].float().cpu().numpy()
    return np.asarray(demo - _state_xy(policy, {STATE: item[STATE][None]})[0])


@torch.inference_mode()
def image_following(
    policy: DiffusionPolicy,
    dataset: WindowSource,
    episode_lengths: Sequence[int],
    max_episodes: int = MAX_EPISODES,
    n_steps: int = N_STEPS,
) -> ImageFollowing | None:
    """Image following of ``policy`` on ``dataset``, whose samples are the steps of episodes of
    ``episode_lengths`` in order (the held-out windows). None without two episodes, image inputs or a
    common stretch of steps. The policy is back in its previous mode afterwards."""
    cfg = policy.config
    if not cfg.image_features or len(episode_lengths) < 2:
        return None
    lengths = list(episode_lengths)[:max_episodes]
    steps = _compare_steps(lengths, cfg.n_obs_steps, cfg.n_action_steps, n_steps)
    if not steps:
        return None
    cols = position_columns(cfg.action_names)
    was_training = policy.training
    policy.eval()
    predicted, implied = [], []
    try:
        for s in steps:
            items = [dataset[_sample_index(lengths, e, s)] for e in range(len(lengths))]
            own = _relative_ends(policy, items, cols)
            demo = np.stack([_demo_relative_end(policy, it, cols) for it in items])
            pairs = [(a, b) for a in range(len(items)) for b in range(len(items)) if a != b]
            swapped = [{**items[a], **{k: items[b][k] for k in cfg.image_features}} for a, b in pairs]
            moved = _relative_ends(policy, swapped, cols)
            for (a, b), m in zip(pairs, moved, strict=True):
                predicted.append(m - own[a])
                implied.append(demo[b] - demo[a])
    finally:
        policy.train(was_training)
    p, q = np.asarray(predicted), np.asarray(implied)
    denom = float(np.sum(q * q))
    slope = float(np.sum(p * q) / denom) if denom > 0 else float("nan")
    return ImageFollowing(slope, float(np.mean(np.linalg.norm(q, axis=1)) * 1000.0), len(p))
