"""Wasserstein-1 distance between force distributions with equal-mass weighting (the paper's metric).

Trajectories differ in length, so pooling samples would favour long ones. Each of the ``M`` trajectories
gets total mass ``1 / M``, spread evenly over its ``n_m`` samples: ``w = 1 / (M n_m)``.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import numpy.typing as npt
from scipy.stats import wasserstein_distance

from farm_core.errors import DataError

FloatArray = npt.NDArray[np.float64]


def equal_mass_samples(trajectories: Sequence[npt.ArrayLike]) -> tuple[FloatArray, FloatArray]:
    """Pool 1-D force trajectories into ``(values, weights)`` with ``w = 1 / (M n_m)`` (weights sum to 1).

    Empty trajectories are skipped (they carry no samples); at least one non-empty one is required.
    """
    arrays = [np.asarray(t, dtype=np.float64).reshape(-1) for t in trajectories]
    arrays = [a for a in arrays if a.size > 0]
    if not arrays:
        raise DataError("no force samples: every trajectory is empty")
    for a in arrays:
        if not np.all(np.isfinite(a)):
            raise DataError("force trajectory contains NaN or infinite values")
    m = len(arrays)
    values = np.concatenate(arrays)
    weights = np.concatenate([np.full(a.size, 1.0 / (m * a.size)) for a in arrays])
    return values, weights


def w1_equal_mass(demos: Sequence[npt.ArrayLike], rollouts: Sequence[npt.ArrayLike]) -> float:
    """W1 distance (same unit as the forces, N) between demonstration and rollout force distributions,
    each trajectory weighted to equal mass."""
    u, uw = equal_mass_samples(demos)
    v, vw = equal_mass_samples(rollouts)
    return float(wasserstein_distance(u, v, u_weights=uw, v_weights=vw))


def weighted_ecdf(values: npt.ArrayLike, weights: npt.ArrayLike) -> tuple[FloatArray, FloatArray]:
    """Sorted values and the weighted empirical CDF at them (last value 1)."""
    x = np.asarray(values, dtype=np.float64)
    w = np.asarray(weights, dtype=np.float64)
    order = np.argsort(x, kind="stable")
    cdf = np.cumsum(w[order])
    return x[order], cdf / cdf[-1]
