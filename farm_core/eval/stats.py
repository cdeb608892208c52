"""Success rates with Wilson score intervals."""

from __future__ import annotations

import math
from collections.abc import Sequence

from scipy.stats import norm

from farm_core.errors import ConfigurationError


def wilson_interval(successes: int, n: int, confidence: float = 0.95) -> tuple[float, float]:
    """Wilson score interval ``(low, high)`` for a binomial proportion, both in [0, 1].

    ``n == 0`` gives the uninformative ``(0.0, 1.0)``.
    """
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


def success_rate(outcomes: Sequence[bool], confidence: float = 0.95) -> tuple[float, tuple[float, float]]:
    """Fraction of successes and its Wilson interval (``nan`` rate for no outcomes)."""
    n = len(outcomes)
    k = sum(bool(o) for o in outcomes)
    return (k / n if n else math.nan), wilson_interval(k, n, confidence)
