"""How long the policy takes to predict one action chunk on this machine (the latency a deployment sees)."""

from __future__ import annotations

import statistics
import time

import numpy as np

from farm_core.datasets.schema import STATE
from farm_core.policy.diffusion import DiffusionPolicy

#: chunks timed after one warm-up chunk; the median is the latency
LATENCY_REPEATS = 5


def chunk_latency_s(policy: DiffusionPolicy, repeats: int = LATENCY_REPEATS) -> float:
    """Median wall time (s) of :meth:`DiffusionPolicy.predict_chunk` on an observation window of the
    policy's shapes (the content does not change the work), after one warm-up call."""
    cfg = policy.config
    _, h, w = cfg.image_shape
    obs: dict[str, np.ndarray] = {n: np.zeros((cfg.n_obs_steps, h, w, 3), np.uint8) for n in cfg.image_features}
    obs[STATE] = np.zeros((cfg.n_obs_steps, cfg.state_dim), np.float32)
    policy.predict_chunk(obs)
    times = []
    for _ in range(max(1, repeats)):
        t0 = time.perf_counter()
        policy.predict_chunk(obs)
        times.append(time.perf_counter() - t0)
    policy.reset()
    return float(statistics.median(times))
