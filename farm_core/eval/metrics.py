"""The paper's evaluation metrics, the one definition that ``farm eval`` and the lab API both use.

* Success rate with a Wilson score interval (95 % by default).
* Wasserstein-1 distance between force distributions with equal-mass weights. Trajectories differ in
  length, so pooling samples would favour long ones: each of the ``M`` trajectories of a side gets total
  mass ``1 / M``, spread evenly over its ``n_m`` samples (``w = 1 / (M n_m)``).

Edge cases, decided once here:

========================================  ========================================================
no outcomes (``n == 0``)                  rate ``None`` (undefined); interval ``(0.0, 1.0)``
no successes / all successes              the interval's low bound is exactly 0 / high bound exactly 1
``successes`` outside ``[0, n]``          :class:`~farm_core.errors.ConfigurationError`
an empty force trajectory                 skipped: it has no samples, so it carries no mass
no force samples on either side           W1 ``None`` (:func:`w1_equal_mass`); :func:`equal_mass_samples`
                                          raises :class:`~farm_core.errors.DataError` (nothing to weigh)
NaN or infinite force samples             :class:`~farm_core.errors.DataError` (a W1 over them means nothing)
unequal sizes (trajectories, lengths)     allowed: each side's weights sum to 1 whatever its sizes
========================================  ========================================================
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import numpy.typing as npt
from scipy.stats import norm, wasserstein_distance

from farm_core.errors import ConfigurationError, DataError

FloatArray = npt.NDArray[np.float64]


# -- success rate ---------------------------------------------------------------------------------------
def wilson_interval(successes: int, n: int, confidence: float = 0.95) -> tuple[float, float]:
    """Wilson score interval ``(low, high)`` of a binomial proportion, both in [0, 1].

    ``n == 0`` gives the uninformative ``(0.0, 1.0)``; no successes give a low bound of exactly 0 and
    all successes a high bound of exactly 1 (not a rounding error away from it)."""
    if n < 0 or successes < 0 or successes > n:
        raise ConfigurationError(f"wilson_interval needs 0 <= successes <= n, got {successes} of {n}")
    if not 0.0 < confidence < 1.0:
        raise ConfigurationError(f"confidence must be in (0, 1), got {confidence}")
    if n == 0:
        return (0.0, 1.0)
    z = float(norm.ppf(0.5 + confidence / 2.0))
    p = successes / n
    z2 = z * z
    denom = 1.0 + z2 / n
    centre = (p + z2 / (2 * n)) / denom
    half = z * math.sqrt(p * (1.0 - p) / n + z2 / (4 * n * n)) / denom
    low = 0.0 if successes == 0 else max(0.0, centre - half)
    high = 1.0 if successes == n else min(1.0, centre + half)
    return (low, high)


def success_rate(outcomes: Sequence[bool], confidence: float = 0.95) -> tuple[float | None, tuple[float, float]]:
    """Fraction of successes (``None`` for no outcomes) and its Wilson interval."""
    n = len(outcomes)
    k = sum(bool(o) for o in outcomes)
    return (k / n if n else None), wilson_interval(k, n, confidence)


# -- force distributions --------------------------------------------------------------------------------
def _trajectories(trajectories: Sequence[npt.ArrayLike]) -> list[FloatArray]:
    arrays = [np.asarray(t, dtype=np.float64).reshape(-1) for t in trajectories]
    arrays = [a for a in arrays if a.size > 0]
    for a in arrays:
        if not np.all(np.isfinite(a)):
            raise DataError("force trajectory contains NaN or infinite values")
    return arrays


def equal_mass_samples(trajectories: Sequence[npt.ArrayLike]) -> tuple[FloatArray, FloatArray]:
    """Pool 1-D force trajectories into ``(values, weights)`` with ``w = 1 / (M n_m)`` (weights sum to 1).

    Empty trajectories are skipped (they carry no samples); at least one non-empty one is required."""
    arrays = _trajectories(trajectories)
    if not arrays:
        raise DataError("no force samples: every trajectory is empty")
    m = len(arrays)
    values = np.concatenate(arrays)
    weights = np.concatenate([np.full(a.size, 1.0 / (m * a.size)) for a in arrays])
    return values, weights


def w1_equal_mass(demos: Sequence[npt.ArrayLike], rollouts: Sequence[npt.ArrayLike]) -> float | None:
    """W1 distance (same unit as the forces, N) between demonstration and rollout force distributions,
    each trajectory weighted to equal mass; ``None`` when either side has no force samples."""
    if not _trajectories(demos) or not _trajectories(rollouts):
        return None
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
