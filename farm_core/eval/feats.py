"""FEATS force for rollouts: the tactile image -> force grid function the evaluation measures with.

When the demonstrations' force came from FEATS, a rollout's force must be a FEATS estimate too (one pass
per tactile frame), made by the process's shared estimator; a mismatch between the weights that estimated
the demonstrations and these is logged once per process.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np

from farm_core.errors import ConfigurationError, FarmError

log = logging.getLogger(__name__)

#: the estimator mismatches already logged by this process
_WARNED: set[str] = set()


def rollout_force_estimator() -> dict[str, Any]:
    """The provenance of the estimator :func:`feats_grid_fn` uses (the process's shared one)."""
    from farm_core.force.pipeline import TactileForcePipeline

    return dict(TactileForcePipeline().estimator.provenance())


def feats_grid_fn(recorded: Mapping[str, Any] | None = None) -> Callable[[np.ndarray], np.ndarray]:
    """Tactile image -> FEATS grid for the rollouts; warns when ``recorded`` (the demonstrations' force
    estimator, :attr:`farm_core.eval.demos.DemoContext.force_estimator`) names other weights."""
    from farm_core.devices.samples import TactileFrame
    from farm_core.eval.demos import force_estimator_mismatch

    try:
        from farm_core.force.pipeline import TactileForcePipeline

        pipe = TactileForcePipeline()
    except (ImportError, OSError, FarmError) as err:
        raise ConfigurationError(
            f"the dataset's force came from FEATS but the estimator is unavailable ({err}): install its weights or "
            "pass --force-source gt"
        ) from err
    mismatch = force_estimator_mismatch(recorded, pipe.estimator.provenance())
    if mismatch is not None and mismatch not in _WARNED:  # once, not at every episode of a run
        _WARNED.add(mismatch)
        log.warning("%s", mismatch)

    def grid(image: np.ndarray) -> np.ndarray:
        return np.asarray(pipe(TactileFrame(t_ns=0, image=image)).estimate.grid_n, dtype=np.float64)

    return grid
