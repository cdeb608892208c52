"""How long the policy takes to predict one action chunk on this machine (the latency a deployment sees)."""

from __future__ import annotations

import time

import numpy as np

from farm_core.datasets.schema import STATE
from farm_core.policy.diffusion import DiffusionPolicy

#: chunks timed after one warm-up chunk; the fastest is the latency
LATENCY_REPEATS = 9


def chunk_latency_s(policy: DiffusionPolicy, repeats: int = LATENCY_REPEATS) -> float:
    """The fastest wall time (s) of :meth:`DiffusionPolicy.predict_chunk` over ``repeats`` calls on an
    observation window of the policy's shapes (the content does not change the work), after one warm-up.

    The fastest, not the median: on a machine that other jobs share (training, a test suite), the median
    measures their load, and a latency above the execution horizon drops every action of every chunk; a
    deployment runs its policy on cores of its own, which the fastest call approximates."""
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
    return float(min(times))
