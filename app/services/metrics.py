"""Evaluation figures for deployment runs: success rate with a Wilson interval, Wasserstein-1 of forces."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from scipy.stats import wasserstein_distance

#: z for a two-sided 95 % interval
Z_95 = 1.959963984540054


def wilson_interval(successes: int, n: int, z: float = Z_95) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion; (0, 1) when ``n`` is 0."""
    if n <= 0:
        return (0.0, 1.0)
    p = successes / n
    denom = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return (max(0.0, centre - half), min(1.0, centre + half))


def equal_mass_w1(demo_traces: Sequence[Sequence[float]], rollout_traces: Sequence[Sequence[float]]) -> float | None:
    """W1 (N) between two sets of force traces, each trace weighted equally: sample weight 1/(M n_m).

    Returns None when either side has no samples.
    """
    u, uw = _pooled(demo_traces)
    v, vw = _pooled(rollout_traces)
    if u.size == 0 or v.size == 0:
        return None
    return float(wasserstein_distance(u, v, u_weights=uw, v_weights=vw))


def _pooled(traces: Sequence[Sequence[float]]) -> tuple[np.ndarray, np.ndarray]:
    kept = [np.asarray(t, dtype=np.float64) for t in traces if len(t) > 0]
    if not kept:
        return np.zeros(0), np.zeros(0)
    m = len(kept)
    values = np.concatenate(kept)
    weights = np.concatenate([np.full(t.size, 1.0 / (m * t.size)) for t in kept])
    return values, weights
