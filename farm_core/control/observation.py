"""What the policy runner observes: the rig's newest samples, their force estimate, and a variant's features."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import numpy as np
import numpy.typing as npt

from farm_core.control.rotation import pose9_from_matrix
from farm_core.datasets.images import resize_area
from farm_core.datasets.schema import (
    FORCE_IMAGE,
    IMAGE,
    IMAGE_FEATURES,
    IMAGE_SIZE,
    POSE_NAMES,
    STATE,
    STATE_NAMES,
    TACTILE_IMAGE,
    Variant,
    check_variant,
)
from farm_core.devices.samples import ArmState, CameraFrame, GripperState, TactileFrame
from farm_core.errors import ConfigurationError

FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True, slots=True)
class ForceEstimate:
    """Force estimate of one tactile frame: total normal force (N, FEATS sign) and the 3x24x32 grid."""

    t_ns: int
    normal_n: float
    grid_n: FloatArray | None = None


#: what turns one tactile frame into a force estimate (FEATS on its image, or the ground truth)
ForceEstimateFn = Callable[[TactileFrame], ForceEstimate]


def ground_truth_force(frame: TactileFrame) -> ForceEstimate:
    """Simulation only: the frame's ground-truth grid as the estimate (use a FEATS estimator on hardware)."""
    if frame.grid_gt_n is None:
        raise ConfigurationError(
            "tactile frame has no ground-truth force grid: use a FEATS estimator (farm_core.force) for real sensors"
        )
    grid = np.asarray(frame.grid_gt_n, dtype=np.float64)
    return ForceEstimate(frame.t_ns, float(grid[2].sum()), grid)


# -- observations ------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class RigSnapshot:
    """The newest samples at a policy tick; ``T_policy_body`` is the end-effector pose in the policy frame."""

    t_ns: int
    T_policy_body: FloatArray
    camera: CameraFrame | None = None
    tactile: TactileFrame | None = None
    force: ForceEstimate | None = None
    gripper: GripperState | None = None
    arm: ArmState | None = None


class ObservationBuilder(Protocol):
    """Turns a snapshot into one observation step: feature name -> array (no observation axis)."""

    def __call__(self, snapshot: RigSnapshot) -> dict[str, np.ndarray]: ...


@dataclass
class VariantObservationBuilder:
    """Builds the features a variant's policy sees from a snapshot.

    ``force_image_fn`` maps a 3x24x32 force grid to the 96x96x3 uint8 force image (needed by ``farm``;
    it must be the dataset builder's function so training and deployment agree).
    ``closed_width_m``: the vision-only binary state is 1 when the grip width is below it.
    Missing devices give zero images; a missing force estimate gives 0 N.
    """

    variant: Variant
    force_image_fn: Callable[[FloatArray], npt.NDArray[np.uint8]] | None = None
    closed_width_m: float = 0.03

    def __post_init__(self) -> None:
        self.variant = check_variant(self.variant)
        if FORCE_IMAGE in IMAGE_FEATURES[self.variant] and self.force_image_fn is None:
            raise ConfigurationError(f"variant '{self.variant}' needs force_image_fn (the dataset's force image)")

    def __call__(self, snapshot: RigSnapshot) -> dict[str, np.ndarray]:
        out: dict[str, np.ndarray] = {}
        blank = np.zeros((IMAGE_SIZE, IMAGE_SIZE, 3), dtype=np.uint8)
        for name in IMAGE_FEATURES[self.variant]:
            if name == IMAGE:
                out[name] = resize_area(snapshot.camera.image, IMAGE_SIZE) if snapshot.camera is not None else blank
            elif name == TACTILE_IMAGE:
                img = snapshot.tactile.image if snapshot.tactile is not None else None
                out[name] = resize_area(img, IMAGE_SIZE) if img is not None else blank
            elif name == FORCE_IMAGE and self.force_image_fn is not None:
                grid = snapshot.force.grid_n if snapshot.force is not None else None
                out[name] = self.force_image_fn(grid if grid is not None else np.zeros((3, 24, 32)))
        force_n = snapshot.force.normal_n if snapshot.force is not None else 0.0
        width_m = snapshot.gripper.width_m if snapshot.gripper is not None else 0.0
        pose = pose9_from_matrix(snapshot.T_policy_body)
        values = {"force_z": force_n, "width": width_m, "gripper_closed": float(width_m < self.closed_width_m)}
        values.update({n: float(pose[i]) for i, n in enumerate(POSE_NAMES)})
        out[STATE] = np.array([values[n] for n in STATE_NAMES[self.variant]], dtype=np.float32)
        return out
