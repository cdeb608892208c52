"""The policy contract of the runner and the evaluation: :class:`ChunkPolicy` and a variant's action layout."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np
import numpy.typing as npt

from farm_core.control.dual_mode import Scheme
from farm_core.control.rotation import matrix_from_pose9
from farm_core.datasets.schema import ACTION_NAMES, POSE_NAMES, Variant, check_variant
from farm_core.errors import DataError

FloatArray = npt.NDArray[np.float64]


@runtime_checkable
class ChunkPolicy(Protocol):
    """What the runner and the evaluation need from a policy.

    ``obs`` maps feature names of :mod:`farm_core.datasets.schema` to arrays with a leading observation
    axis ``(n_obs_steps, ...)``, oldest first: images ``(To, 96, 96, 3)`` uint8 RGB, ``observation.state``
    ``(To, D)`` float32, raw (the policy normalises). The result is ``(n_actions, action_dim)`` in the
    variant's :data:`~farm_core.datasets.schema.ACTION_NAMES` order, raw units; row 0 is the action for the
    newest observation's step (diffusion_policy slices its prediction from ``To - 1`` the same way).
    """

    def predict_chunk(self, obs: dict[str, np.ndarray]) -> np.ndarray: ...


@dataclass(frozen=True, slots=True)
class DecodedAction:
    """One action in runner terms: ``T_policy_body`` 4x4 target pose in the policy frame; gripper part."""

    T_policy_body: FloatArray
    width_m: float | None
    force_n: float | None
    closed: float | None


@dataclass(frozen=True)
class ActionLayout:
    """The action vector of a variant: names in order (pose 3 + 6D rotation, then width/force or closed)."""

    variant: Variant
    names: tuple[str, ...]

    @classmethod
    def for_variant(cls, variant: str) -> ActionLayout:
        v = check_variant(variant)
        return cls(v, ACTION_NAMES[v])

    @property
    def dim(self) -> int:
        return len(self.names)

    @property
    def gripper_scheme(self) -> Scheme:
        """The gripper controller scheme the variant's actions need."""
        if "gripper_closed" in self.names:
            return "binary"
        if "force_z" in self.names:
            return "dual"
        return "width"

    def decode(self, action: npt.ArrayLike) -> DecodedAction:
        a = np.asarray(action, dtype=np.float64).reshape(-1)
        if a.shape[0] != self.dim:
            raise DataError(
                f"action has {a.shape[0]} components, the '{self.variant}' layout needs {self.dim} ({self.names})"
            )
        idx = {n: i for i, n in enumerate(self.names)}
        pose = np.array([a[idx[n]] for n in POSE_NAMES])
        return DecodedAction(
            T_policy_body=matrix_from_pose9(pose),
            width_m=float(a[idx["width"]]) if "width" in idx else None,
            force_n=float(a[idx["force_z"]]) if "force_z" in idx else None,
            closed=float(a[idx["gripper_closed"]]) if "gripper_closed" in idx else None,
        )
