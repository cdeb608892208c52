"""Tactile frame -> FEATS estimate -> force image + totals: the one path the recorder and the controller
use, on the real GelSight Mini and on the simulated one alike."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from farm_core.devices.samples import TactileFrame
from farm_core.errors import DataError
from farm_core.force.estimator import SIM_WEIGHTS, FeatsEstimate, ForceEstimator, shared_estimator
from farm_core.force.force_image import ForceImageConfig, force_image


@dataclass(frozen=True)
class TactileForce:
    """The force read from one tactile frame.

    ``estimate``: grid (3x24x32, N per cell) and totals (N); ``force_image``: ``size`` x ``size`` x 3 uint8
    (shear x, shear y, normal z; see :mod:`farm_core.force.force_image`); ``normal_force_n``: total normal
    force (N, negative when pressing); ``grid_gt_n``: the simulator's ground truth when there is one.
    """

    t_ns: int
    seq: int
    estimate: FeatsEstimate
    force_image: npt.NDArray[np.uint8]
    grid_gt_n: npt.NDArray[np.float64] | None = None

    @property
    def normal_force_n(self) -> float:
        return self.estimate.fz_n

    @property
    def total_n(self) -> npt.NDArray[np.float64]:
        return self.estimate.total_n


class TactileForcePipeline:
    """Callable on :class:`TactileFrame` (or a batch of them). ``raw=True`` when the frames are raw sensor
    frames rather than the FEATS 320x240 crop. Defaults: the shipped sim-trained estimator, shared by
    every pipeline of the process (:func:`farm_core.force.estimator.shared_estimator`)."""

    def __init__(
        self,
        estimator: ForceEstimator | None = None,
        image_config: ForceImageConfig | None = None,
        raw: bool = False,
    ) -> None:
        self.estimator = estimator or shared_estimator()
        self.image_config = image_config or ForceImageConfig()
        self.raw = raw

    @classmethod
    def for_sensor(
        cls,
        sensor: Any,
        weights: str | Path = SIM_WEIGHTS,
        threads: int | None = None,
        raw: bool = False,
        device: str | None = None,
    ) -> TactileForcePipeline:
        """The pipeline for the frames of ``sensor`` (a :class:`~farm_core.devices.interfaces.TactileSensor`,
        or None): the process's shared estimator for ``weights`` on ``device`` (None: see
        :func:`~farm_core.force.estimator.feats_device`), registering the marker shear to the sensor's own
        no-contact pattern when the rig gives it one (``marker_reference``)."""
        reference = getattr(sensor, "marker_reference", None)
        return cls(shared_estimator(weights, threads=threads, marker_reference=reference, device=device), raw=raw)

    def __call__(self, frame: TactileFrame) -> TactileForce:
        return self.process_batch([frame])[0]

    def process_batch(self, frames: Sequence[TactileFrame]) -> list[TactileForce]:
        """One forward pass for all ``frames``."""
        for f in frames:
            if f.image is None:
                raise DataError(
                    f"tactile frame seq {f.seq} has no image: attach a tactile renderer to the simulated pad "
                    "(sim.tactile.render.default_renderer) or check the sensor"
                )
        estimates = self.estimator.estimate_batch([f.image for f in frames if f.image is not None], raw=self.raw)
        return [
            TactileForce(
                t_ns=f.t_ns,
                seq=f.seq,
                estimate=e,
                force_image=force_image(e.grid_n, self.image_config),
                grid_gt_n=f.grid_gt_n,
            )
            for f, e in zip(frames, estimates, strict=True)
        ]
