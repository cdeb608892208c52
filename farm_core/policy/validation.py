"""Held-out chunk error: how far the policy's predicted action chunks are from demonstrations it did not see.

diffusion_policy logs the action error of sampled trajectories against held-out demonstrations as a fast
proxy of rollout success; this is the same measure in the lab's units. For each held-out window the policy
samples its executed chunk (the ``n_action_steps`` actions from the current step on, DDIM as at deployment,
fixed initial noise so two calls agree) and the error is the Euclidean distance between the predicted and
the demonstrated TCP positions (``x``, ``y``, ``z`` of the action), in centimetres, averaged over the chunk's
steps. The first step's error is reported apart: it is where a rollout starts to diverge.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import torch

from farm_core.datasets.schema import ACTION
from farm_core.errors import ConfigurationError
from farm_core.policy.data import WindowSource
from farm_core.policy.diffusion import DiffusionPolicy

#: the action components whose error the proxy measures (TCP position, m)
POSITION_NAMES = ("x", "y", "z")
#: held-out windows drawn for one measurement (evenly spaced over the held-out samples)
DEFAULT_VAL_SAMPLES = 64


@dataclass(frozen=True)
class ChunkError:
    """Mean and 95th percentile of the chunk's position error, and the first step's mean error (cm)."""

    mean_cm: float
    p95_cm: float
    first_step_cm: float
    n_windows: int

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def position_columns(action_names: Sequence[str]) -> list[int]:
    """Indices of x, y, z in the action vector; raises when the action has no TCP position."""
    missing = [n for n in POSITION_NAMES if n not in action_names]
    if missing:
        raise ConfigurationError(f"the action has no {', '.join(missing)} component: no chunk error to measure")
    return [list(action_names).index(n) for n in POSITION_NAMES]


def evenly_spaced(n_items: int, n_samples: int) -> list[int]:
    """``min(n_items, n_samples)`` indices spread evenly over ``range(n_items)``."""
    if n_items <= 0:
        return []
    k = min(n_items, n_samples)
    return sorted({round(float(i)) for i in np.linspace(0, n_items - 1, k)})


@torch.inference_mode()
def chunk_error(
    policy: DiffusionPolicy,
    dataset: WindowSource,
    n_samples: int = DEFAULT_VAL_SAMPLES,
    batch_size: int = 32,
    seed: int = 0,
) -> ChunkError:
    """The held-out chunk error of ``policy`` on ``dataset`` (windows of the policy's horizons).

    The policy is put in eval mode for the measurement and back into its previous mode afterwards.
    """
    cfg = policy.config
    cols = position_columns(cfg.action_names)
    indices = evenly_spaced(len(dataset), n_samples)
    if not indices:
        raise ConfigurationError("the held-out set has no samples")
    was_training = policy.training
    policy.eval()
    gen = torch.Generator().manual_seed(seed)
    start = cfg.n_obs_steps - 1
    errors: list[np.ndarray] = []
    try:
        for b0 in range(0, len(indices), batch_size):
            items = [dataset[i] for i in indices[b0 : b0 + batch_size]]
            batch = {k: torch.stack([it[k] for it in items]).to(policy.device) for k in items[0]}
            noise = policy.initial_noise(len(items), gen)
            pred = policy.generate_actions(batch, noise=noise).float().cpu().numpy()
            true = batch[ACTION][:, start : start + cfg.n_action_steps].float().cpu().numpy()
            pad = batch["action_is_pad"][:, start : start + cfg.n_action_steps].cpu().numpy()
            dist = np.linalg.norm(pred[..., cols] - true[..., cols], axis=-1) * 100.0
            errors.append(np.where(pad, np.nan, dist))
    finally:
        policy.train(was_training)
    err = np.concatenate(errors, axis=0)
    return ChunkError(
        mean_cm=float(np.nanmean(err)),
        p95_cm=float(np.nanpercentile(err, 95)),
        first_step_cm=float(np.nanmean(err[:, 0])),
        n_windows=int(err.shape[0]),
    )
