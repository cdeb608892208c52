"""The error floor of normal-force estimation on the generator's data: the force scale no image shows.

Two of :class:`~sim.tactile.dataset.TactileDataGenerator`'s per-sample draws change the force without
changing the frame:

* the gel stiffness ``k`` (``1 +- stiffness_spread``): the same indentation renders the same frame, and its
  force is proportional to ``k``;
* the common gain ``g`` of the sensor's lights (:data:`~sim.tactile.dataset.LIGHT_GAIN_RANGE`, on the
  randomised share of the samples): the shading is the lights' gain times the gel's slopes, so an indenter
  of radius ``R`` under gain ``g`` renders (within a grey level, ``tests/force/test_force_floor.py``) the
  frame of one of radius ``R / g`` under gain 1 pressed ``g`` times deeper into the same footprint, whose
  force is ``g`` times as large. The indenters' sizes are drawn over wide ranges, so the frame does not
  tell the two apart.

An estimator that read the indentation perfectly would still be off by the factor ``s = g / k`` (up to the
one constant it can choose best), so its mean absolute error of the total normal force is at least
``mean(|fz|) * min_c E|c s - 1|``. The lights' per-channel factors and directions are left out, so this is
a lower bound of the floor the generator sets.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np
import numpy.typing as npt

from sim.tactile.dataset import LIGHT_GAIN_RANGE, DatasetConfig

F64 = npt.NDArray[np.float64]

#: Monte Carlo draws of the unseen scale, and their seed (the floor is then a fixed number per config)
FLOOR_DRAWS = 200_000
FLOOR_SEED = 0


def unseen_force_scales(config: DatasetConfig, n: int, seed: int = FLOOR_SEED) -> F64:
    """``n`` draws of the factor ``s = g / k`` (light gain over relative stiffness) by which a sample's
    force differs from the force of the frame's nominal reading, with the generator's distributions."""
    rng = np.random.default_rng(seed)
    k = 1.0 + rng.uniform(-config.stiffness_spread, config.stiffness_spread, n)
    randomised = np.zeros(n, bool)
    if config.randomize_appearance:
        randomised = rng.random(n) >= config.nominal_fraction
    g = np.where(randomised, rng.uniform(*LIGHT_GAIN_RANGE, n), 1.0)
    return np.asarray(g / k, np.float64)


@lru_cache(maxsize=16)  # a fixed number per (frozen) config: train and evaluate ask twice
def relative_floor(config: DatasetConfig, draws: int = FLOOR_DRAWS, seed: int = FLOOR_SEED) -> float:
    """``min_c E|c s - 1|`` over the unseen scale ``s``: the floor of the normal-force error as a fraction
    of ``|fz|``. The best ``c`` is the median of ``1 / s`` weighted by ``s`` (``E|c s - 1| = E[s |c - 1/s|]``)."""
    s = unseen_force_scales(config, draws, seed)
    inv = 1.0 / s
    order = np.argsort(inv)
    cum = np.cumsum(s[order])
    c = float(inv[order][int(np.searchsorted(cum, 0.5 * cum[-1]))])
    return float(np.mean(np.abs(c * s - 1.0)))


def fz_mae_floor_n(fz_true_n: npt.ArrayLike, config: DatasetConfig | None = None) -> float:
    """The least mean absolute error (N) of the total normal force any estimator can reach on samples with
    these true totals ``fz_true_n`` (N, any sign), drawn with ``config``."""
    fz = np.abs(np.asarray(fz_true_n, np.float64))
    if fz.size == 0:
        raise ValueError("no samples: the floor needs the true normal totals of at least one sample")
    return float(fz.mean()) * relative_floor(config or DatasetConfig())
