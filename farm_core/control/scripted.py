"""Scripted :class:`~farm_core.control.actions.ChunkPolicy` implementations for smoke runs and tests.

- :class:`GoToPolicy`: each chunk moves the pose from the observed one towards a goal pose at a bounded
  speed (row ``k`` is ``k`` steps of ``action_dt_s`` along the way) with a constant gripper target.
- :class:`DelayedPolicy`: wraps a policy and sleeps before answering (an inference time in real time).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from farm_core.control.actions import ActionLayout, ChunkPolicy
from farm_core.control.rotation import matrix_from_rot6d, pose9_from_matrix
from farm_core.datasets.schema import POSE_NAMES, STATE, STATE_NAMES
from farm_core.errors import DataError


@dataclass
class GoToPolicy:
    """Move towards ``goal_pose`` (4x4 pose, policy frame) at ``speed_m_s``; gripper target from the fields.

    ``width_m``/``force_n`` feed the continuous layouts (force only where the layout has it), ``closed``
    the binary one. The orientation is held at the goal's. ``n_actions`` rows per chunk.
    """

    layout: ActionLayout
    goal_pose: npt.NDArray[np.float64]
    speed_m_s: float = 0.1
    action_dt_s: float = 1.0 / 7.0
    n_actions: int = 32
    width_m: float = 0.08
    force_n: float = 0.0
    closed: float = 0.0
    calls: int = 0

    def current_position(self, obs: dict[str, np.ndarray]) -> npt.NDArray[np.float64]:
        """Newest observed position (m) from the state vector."""
        if STATE not in obs:
            raise DataError(f"observation lacks '{STATE}'")
        names = STATE_NAMES[self.layout.variant]
        state = np.asarray(obs[STATE], dtype=np.float64)[-1]
        return np.array([state[names.index(n)] for n in POSE_NAMES[:3]])

    def predict_chunk(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        self.calls += 1
        p0 = self.current_position(obs)
        goal = np.asarray(self.goal_pose, dtype=np.float64)
        delta = goal[:3, 3] - p0
        dist = float(np.linalg.norm(delta))
        step = self.speed_m_s * self.action_dt_s
        pose_goal = pose9_from_matrix(goal)
        # keep the 6D part a proper rotation (Gram-Schmidt), as a trained policy's output would be used
        pose_goal[3:] = pose9_from_matrix(_with_rotation(goal, matrix_from_rot6d(pose_goal[3:])))[3:]
        rows = []
        for k in range(self.n_actions):
            frac = 1.0 if dist < 1e-12 else min(1.0, (k + 1) * step / dist)
            pos = p0 + delta * frac
            values = {n: float(v) for n, v in zip(POSE_NAMES, np.concatenate([pos, pose_goal[3:]]), strict=True)}
            values.update({"width": self.width_m, "force_z": self.force_n, "gripper_closed": self.closed})
            rows.append([values[n] for n in self.layout.names])
        return np.asarray(rows, dtype=np.float32)


def _with_rotation(T: npt.NDArray[np.float64], R: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
    out = np.array(T, dtype=np.float64)
    out[:3, :3] = R
    return out


@dataclass
class DelayedPolicy:
    """Answers like ``inner`` after sleeping ``delay_s`` seconds (a slow inference, in real time)."""

    inner: ChunkPolicy
    delay_s: float

    def predict_chunk(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        time.sleep(self.delay_s)
        return self.inner.predict_chunk(obs)
