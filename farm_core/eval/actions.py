"""A task environment that takes a variant's actions (what the policy predicts) instead of the FARM action."""

from __future__ import annotations

from typing import Any

import numpy as np
import numpy.typing as npt

from farm_core.datasets.schema import ACTION_NAMES, POSE_NAMES, Variant, check_variant
from farm_core.errors import DataError
from farm_core.eval.observation import Obs


class VariantActionEnv:
    """A task environment taking the variant's actions (:data:`~farm_core.datasets.schema.ACTION_NAMES`).

    The wrapped environment takes the 11-dim FARM action (pose 9, width m, force N). ``force-aware`` and
    ``farm`` actions pass unchanged; ``tactile-aware`` gets target force 0 (its environment's gripper runs
    the width-only scheme); ``vision-only`` maps ``gripper_closed >= binary_threshold`` to the fully
    closed width and otherwise to the fully open width (the binary scheme of
    :class:`~farm_core.control.dual_mode.DualModeController`, with its goals at the width map's limits).
    """

    def __init__(
        self,
        env: Any,
        variant: str,
        closed_width_m: float = 0.0,
        open_width_m: float = 0.1,
        binary_threshold: float = 0.5,
    ) -> None:
        self.env = env
        self.variant: Variant = check_variant(variant)
        self.names = ACTION_NAMES[self.variant]
        self.closed_width_m = closed_width_m
        self.open_width_m = open_width_m
        self.binary_threshold = binary_threshold

    def to_env_action(self, action: npt.ArrayLike) -> npt.NDArray[np.float64]:
        a = np.asarray(action, dtype=np.float64).reshape(-1)
        if a.shape != (len(self.names),):
            raise DataError(f"a '{self.variant}' action has {len(self.names)} components {self.names}, got {a.shape}")
        v = dict(zip(self.names, a.tolist(), strict=True))
        if "gripper_closed" in v:
            closed = v["gripper_closed"] >= self.binary_threshold
            width, force = (self.closed_width_m if closed else self.open_width_m), 0.0
        else:
            width, force = v["width"], v.get("force_z", 0.0)
        return np.array([*(v[n] for n in POSE_NAMES), width, force], dtype=np.float64)

    def reset(self, *, seed: int | None = None) -> tuple[Obs, dict[str, Any]]:
        obs, info = self.env.reset(seed=seed)
        return obs, info

    def step(self, action: np.ndarray) -> tuple[Obs, float, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = self.env.step(self.to_env_action(action))
        return obs, float(reward), bool(terminated), bool(truncated), info

    def close(self) -> None:
        close = getattr(self.env, "close", None)
        if callable(close):
            close()
