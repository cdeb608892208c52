"""Safety limits for policy rollouts: workspace box, target speed limits, end-effector wrench threshold.

Targets are clamped (never rejected): the position into the workspace box, then the step from the previous
target to at most ``max_linear_speed_m_s * dt`` in translation and ``max_angular_speed_rad_s * dt`` in
rotation. An external wrench above the force or torque threshold, or an arm in error, ends the rollout
with :class:`~farm_core.errors.SafetyError`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from farm_core.control.rotation import axis_angle_from_matrix, matrix_from_axis_angle
from farm_core.errors import ConfigurationError, SafetyError

FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True)
class SafetyConfig:
    """Limits in the robot base frame (m, m/s, rad/s, N, N m)."""

    workspace_min_m: tuple[float, float, float] = (0.2, -0.5, 0.0)
    workspace_max_m: tuple[float, float, float] = (0.8, 0.5, 0.7)
    max_linear_speed_m_s: float = 0.25
    max_angular_speed_rad_s: float = 1.0
    max_force_n: float = 40.0
    max_torque_nm: float = 4.0
    workspace_enabled: bool = True

    def __post_init__(self) -> None:
        if any(hi <= lo for lo, hi in zip(self.workspace_min_m, self.workspace_max_m, strict=True)):
            raise ConfigurationError("SafetyConfig: workspace_max_m must exceed workspace_min_m on every axis")
        if min(self.max_linear_speed_m_s, self.max_angular_speed_rad_s, self.max_force_n, self.max_torque_nm) <= 0:
            raise ConfigurationError("SafetyConfig: speed and wrench limits must be > 0")


@dataclass
class ClampReport:
    """What :meth:`SafetyLimits.clamp_target` changed."""

    workspace_clamped: bool = False
    linear_speed_clamped: bool = False
    angular_speed_clamped: bool = False


@dataclass
class SafetyLimits:
    """Applies a :class:`SafetyConfig`; counts clamps for the rollout summary."""

    config: SafetyConfig = field(default_factory=SafetyConfig)
    clamps: int = 0

    def clamp_target(
        self, T_target: npt.ArrayLike, T_previous: npt.ArrayLike | None, dt_s: float
    ) -> tuple[FloatArray, ClampReport]:
        """Clamp a 4x4 target (base frame) given the previous target and the time between them."""
        c = self.config
        T = np.array(T_target, dtype=np.float64)
        rep = ClampReport()
        if c.workspace_enabled:
            p = np.clip(T[:3, 3], c.workspace_min_m, c.workspace_max_m)
            rep.workspace_clamped = bool(np.any(p != T[:3, 3]))
            T[:3, 3] = p
        if T_previous is not None and dt_s > 0:
            P = np.asarray(T_previous, dtype=np.float64)
            dp = T[:3, 3] - P[:3, 3]
            dist = float(np.linalg.norm(dp))
            step = c.max_linear_speed_m_s * dt_s
            if dist > step:
                T[:3, 3] = P[:3, 3] + dp * (step / dist)
                rep.linear_speed_clamped = True
            rv = axis_angle_from_matrix(T[:3, :3] @ P[:3, :3].T)
            ang = float(np.linalg.norm(rv))
            max_ang = c.max_angular_speed_rad_s * dt_s
            if ang > max_ang:
                T[:3, :3] = matrix_from_axis_angle(rv * (max_ang / ang)) @ P[:3, :3]
                rep.angular_speed_clamped = True
        if rep.workspace_clamped or rep.linear_speed_clamped or rep.angular_speed_clamped:
            self.clamps += 1
        return T, rep

    def check_wrench(self, wrench_ee: npt.ArrayLike) -> None:
        """Raise :class:`SafetyError` if the external force or torque exceeds its threshold."""
        w = np.asarray(wrench_ee, dtype=np.float64).reshape(6)
        f = float(np.linalg.norm(w[:3]))
        tau = float(np.linalg.norm(w[3:]))
        c = self.config
        if f > c.max_force_n:
            raise SafetyError(
                f"end-effector force {f:.1f} N exceeds the limit of {c.max_force_n:.1f} N: rollout stopped; "
                "check the scene for a collision before the next rollout"
            )
        if tau > c.max_torque_nm:
            raise SafetyError(
                f"end-effector torque {tau:.2f} N m exceeds the limit of {c.max_torque_nm:.2f} N m: rollout "
                "stopped; check the scene for a collision before the next rollout"
            )

    def check_arm_error(self, error: str | None) -> None:
        """Raise :class:`SafetyError` if the arm reports an error/reflex."""
        if error is not None:
            raise SafetyError(f"arm reported '{error}': rollout stopped; recover the arm before continuing")
