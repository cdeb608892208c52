"""The policy runner's configuration (timing and frames) and the result of one session."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from farm_core.errors import ConfigurationError

FloatArray = npt.NDArray[np.float64]


def pose_or_identity(T: tuple[tuple[float, ...], ...] | None) -> FloatArray:
    if T is None:
        return np.eye(4)
    m = np.asarray(T, dtype=np.float64)
    if m.shape != (4, 4):
        raise ConfigurationError(f"RunnerConfig pose must be 4x4, got shape {m.shape}")
    return m


@dataclass(frozen=True)
class RunnerConfig:
    """Runner timing and frames.

    ``action_dt_s``: time between consecutive actions of a chunk (default ``1 / policy_rate_hz``); it must
    be the training dataset's step (tactile period x ``SyncConfig.subsample``). Actions run at their own
    times, so a tick rate other than ``1 / action_dt_s`` drops or holds actions, never stretches the plan.
    ``n_action_steps``: execution horizon, actions used from each chunk (16).
    ``prefetch_margin_steps``: inference of the next chunk starts when the scheduled actions cover less
    than the expected inference time plus this many steps.
    ``action_latency_s``: actions due before ``arrival + action_latency_s`` are dropped on arrival.
    ``simulated_inference_latency_s``: stepped mode only; a chunk becomes available this long after its
    observation (None: the measured inference time).
    ``T_base_policy``: pose of the policy (dataset) frame in the robot base; ``T_body_ee``: end effector in
    the gripper body frame the policy predicts (both identity when None).
    ``max_duration_s``: the rollout ends after this much rig time.
    ``warm_start``: real-time mode: infer the first chunk before the rollout clock starts (its actions
    are still dropped if stale), so the first ticks do not wait for it.
    ``inference_nice``: real-time mode, Linux: the inference thread's nice increment, so that its CPU work
    (and the torch threads it starts) yields to the control threads (0: unchanged).
    """

    policy_rate_hz: float = 7.0
    action_dt_s: float | None = None
    n_action_steps: int = 16
    first_action_offset_steps: int = 0
    n_obs_steps: int = 2
    prefetch_margin_steps: int = 1
    action_latency_s: float = 0.0
    simulated_inference_latency_s: float | None = 0.0
    tactile_timeout_s: float = 0.5
    max_duration_s: float = 60.0
    warm_start: bool = True
    inference_nice: int = 10
    T_base_policy: tuple[tuple[float, ...], ...] | None = None
    T_body_ee: tuple[tuple[float, ...], ...] | None = None

    def __post_init__(self) -> None:
        if self.policy_rate_hz <= 0 or (self.action_dt_s is not None and self.action_dt_s <= 0):
            raise ConfigurationError("RunnerConfig: policy_rate_hz and action_dt_s must be > 0")
        if self.n_action_steps < 1 or self.n_obs_steps < 1:
            raise ConfigurationError("RunnerConfig: n_action_steps and n_obs_steps must be >= 1")
        pose_or_identity(self.T_base_policy)
        pose_or_identity(self.T_body_ee)

    @property
    def dt_s(self) -> float:
        return self.action_dt_s if self.action_dt_s is not None else 1.0 / self.policy_rate_hz


@dataclass
class RunResult:
    """Outcome and timing statistics of one runner session.

    ``reason``: ``"duration"``, ``"done"`` (the done callback said so), ``"stopped"``, ``"safety"`` or
    ``"error"``; ``error`` the message in the last two cases. ``ticks_waiting_on_inference``: policy
    ticks after the first chunk at which no action was scheduled because the next chunk had not arrived
    (the tick itself never blocks). ``control_periods_s``/``policy_periods_s``: measured intervals between
    consecutive gripper steps / policy ticks (rig clock); ``executed``: (chunk number, row in the chunk,
    lateness s = tick time - action time) of every executed action; ``control_latency_s``: tactile frame time to
    controller step. ``force_trace``: (t_s since start, filtered normal force N).
    """

    reason: str = "duration"
    error: str | None = None
    duration_s: float = 0.0
    policy_ticks: int = 0
    actions_executed: int = 0
    actions_dropped: int = 0
    ticks_without_action: int = 0
    ticks_waiting_on_inference: int = 0
    chunks: int = 0
    control_steps: int = 0
    safety_clamps: int = 0
    inference_latency_s: list[float] = field(default_factory=list)
    control_periods_s: list[float] = field(default_factory=list)
    control_latency_s: list[float] = field(default_factory=list)
    policy_periods_s: list[float] = field(default_factory=list)
    force_trace: list[tuple[float, float]] = field(default_factory=list)
    executed: list[tuple[int, int, float]] = field(default_factory=list)
