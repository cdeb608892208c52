"""Rollouts of a chunk policy in Gymnasium-style task environments, and their summary.

Environment protocol (``sim.tasks`` implements it): ``reset(seed=...) -> (obs, info)``;
``step(action) -> (obs, reward, terminated, truncated, info)``; one step executes one action of the
variant's layout at the policy rate. ``info["success"]`` (bool) and ``info["failure"]`` (reason or None)
report the automatic success detection; the normal grip force (N, FEATS sign) is read by
:func:`default_force` and the time from ``info["time_s"]`` (or ``info["t_s"]``) when present.
Observations are single steps; ``obs_fn`` maps an environment observation to the policy's features
(feature -> array, identity by default) and the last ``n_obs_steps`` of them are stacked as the policy
expects (diffusion_policy's multi-step wrapper).
"""

from __future__ import annotations

import contextlib
import logging
import math
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
import numpy.typing as npt

from farm_core.control.actions import ChunkPolicy
from farm_core.errors import ConfigurationError, DataError, SafetyError
from farm_core.eval.episode import EpisodeHook, EpisodeLimits, info_time_s, run_episode
from farm_core.eval.metrics import success_rate, w1_equal_mass
from farm_core.eval.records import RolloutRecord, peak_force

log = logging.getLogger(__name__)

Obs = dict[str, np.ndarray]
Info = dict[str, Any]

#: keys tried, in order, in ``info`` and then in the observation, for the scalar normal grip force (N, FEATS sign)
FORCE_KEYS = ("force_z_n", "normal_force_n", "force_n", "grip_force_n")


class RolloutEnv(Protocol):
    """What a rollout needs of an environment: Gymnasium-style ``reset`` and ``step`` (see the module
    docstring); :class:`sim.tasks.env.TaskEnv` is one."""

    def reset(self, *, seed: int | None = None) -> tuple[Obs, Info]: ...

    def step(self, action: np.ndarray) -> tuple[Obs, float, bool, bool, Info]: ...


ForceFn = Callable[[Obs, Info], float | None]


def default_force(obs: Obs, info: Info) -> float | None:
    """The normal force: the first scalar of :data:`FORCE_KEYS` in ``info``, then in ``obs`` (None if absent).

    A 3-vector under ``force_n`` is (fx, fy, fz) and gives its z component."""
    for source in (info, obs):
        for key in FORCE_KEYS:
            if key in source and source[key] is not None:
                a = np.asarray(source[key], dtype=np.float64)
                if a.size == 1:
                    return float(a.reshape(()))
                if a.shape == (3,):
                    return float(a[2])
    return None


def env_time_s(info: Info, step: int, dt_s: float) -> float:
    """The environment's time from ``info`` (:data:`TIME_KEYS`), else ``step * dt_s``."""
    t = info_time_s(info)
    return step * dt_s if t is None else t


@dataclass(frozen=True)
class RolloutConfig:
    """How rollouts run.

    ``n_obs_steps``: observation history given to the policy; ``n_action_steps``: actions executed per
    chunk; ``skip_actions``: leading rows of each chunk skipped (models inference latency in a paused
    simulation: ``ceil(latency / dt)``); ``max_steps``: a rollout not terminated by then is truncated
    with failure ``"timeout"``; ``dt_s``: step time when the env gives no ``info["t_s"]``.
    """

    n_obs_steps: int = 2
    n_action_steps: int = 16
    skip_actions: int = 0
    max_steps: int = 400
    dt_s: float = 1.0 / 7.0

    def __post_init__(self) -> None:
        if self.n_obs_steps < 1 or self.n_action_steps < 1 or self.max_steps < 1 or self.skip_actions < 0:
            raise ConfigurationError("RolloutConfig: horizons and max_steps must be >= 1, skip_actions >= 0")


def _stack(history: deque[Obs], n: int) -> Obs:
    hist = list(history)
    while len(hist) < n:
        hist.insert(0, hist[0])
    return {k: np.stack([np.asarray(h[k]) for h in hist]) for k in hist[-1]}


class ChunkAgent(EpisodeHook):
    """A chunk policy as an episode agent: the last ``n_obs_steps`` observations (through ``obs_fn``)
    stacked, one chunk predicted whenever the previous one is spent, its rows from ``skip_actions`` on
    executed one per step (diffusion_policy's multi-step wrapper). It is also the hook that keeps the
    observation history."""

    def __init__(self, policy: ChunkPolicy, config: RolloutConfig, obs_fn: Callable[[Obs], Obs] | None = None) -> None:
        self.policy = policy
        self.config = config
        self.obs_fn = obs_fn or (lambda o: o)
        self.history: deque[Obs] = deque(maxlen=config.n_obs_steps)
        self.queue: deque[npt.NDArray[np.float64]] = deque()

    def reset(self, env: object, obs: Obs) -> None:
        self.history.clear()
        self.history.append(self.obs_fn(obs))
        self.queue.clear()

    def after_step(self, obs: Obs, info: Info) -> None:
        self.history.append(self.obs_fn(obs))

    def act(self, obs: Obs, info: Info) -> npt.NDArray[np.float64]:
        if not self.queue:
            cfg = self.config
            chunk = np.asarray(self.policy.predict_chunk(_stack(self.history, cfg.n_obs_steps)))
            if chunk.ndim != 2:
                raise DataError(f"policy returned a chunk of shape {chunk.shape}; expected (n_actions, action_dim)")
            rows = chunk[cfg.skip_actions : cfg.skip_actions + cfg.n_action_steps]
            if rows.shape[0] == 0:
                raise DataError(
                    f"policy chunk of {chunk.shape[0]} actions leaves none after skipping {cfg.skip_actions}"
                )
            self.queue.extend(rows)
        return self.queue.popleft()


class ForceTrace(EpisodeHook):
    """The episode's normal force samples (``force_fn``, finite ones) and their times (s)."""

    def __init__(self, force_fn: ForceFn, dt_s: float) -> None:
        self.force_fn = force_fn
        self.dt_s = dt_s
        self.t_s: list[float] = []
        self.f_n: list[float] = []
        self.steps = 0

    def _sample(self, obs: Obs, info: Info) -> None:
        f = self.force_fn(obs, info)
        if f is not None and math.isfinite(f):
            self.t_s.append(env_time_s(info, self.steps, self.dt_s))
            self.f_n.append(f)

    def on_reset(self, obs: Obs, info: Info) -> None:
        self.steps = 0
        self.t_s, self.f_n = [], []
        self._sample(obs, info)

    def after_step(self, obs: Obs, info: Info) -> None:
        self.steps += 1
        self._sample(obs, info)


def run_rollout(
    env: RolloutEnv,
    policy: ChunkPolicy,
    seed: int,
    index: int = 0,
    config: RolloutConfig | None = None,
    force_fn: ForceFn = default_force,
    obs_fn: Callable[[Obs], Obs] | None = None,
) -> RolloutRecord:
    """One rollout from ``env.reset(seed=seed)`` until terminated/truncated or ``max_steps``
    (:func:`farm_core.eval.episode.run_episode` with a :class:`ChunkAgent`)."""
    cfg = config or RolloutConfig()
    reset = getattr(policy, "reset", None)
    if callable(reset):
        reset()
    wall0 = time.perf_counter()
    agent = ChunkAgent(policy, cfg, obs_fn)
    trace = ForceTrace(force_fn, cfg.dt_s)
    ep = run_episode(
        env, agent, seed, hooks=(agent, trace), limits=EpisodeLimits(max_steps=cfg.max_steps), catch=(SafetyError,)
    )
    failure: str | None
    if ep.error is not None:
        success, failure = False, f"safety: {ep.error}"
    else:
        success = bool(ep.info.get("success", False))
        failure = None if success else (ep.info.get("failure") or ("timeout" if not ep.terminated else "unknown"))
    return RolloutRecord(
        index=index,
        seed=seed,
        success=success,
        failure=None if success else str(failure),
        steps=ep.steps,
        duration_s=env_time_s(ep.info, ep.steps, cfg.dt_s),
        wall_s=time.perf_counter() - wall0,
        peak_force_n=peak_force(trace.f_n),
        terminated=ep.terminated,
        truncated=ep.truncated or (not ep.terminated and ep.steps >= cfg.max_steps),
        force_t_s=trace.t_s,
        force_n=trace.f_n,
    )


def run_rollouts(
    env_factory: Callable[[], RolloutEnv],
    policy: ChunkPolicy,
    n: int,
    seed: int,
    config: RolloutConfig | None = None,
    force_fn: ForceFn = default_force,
    progress: Callable[[RolloutRecord], None] | None = None,
    obs_fn: Callable[[Obs], Obs] | None = None,
) -> list[RolloutRecord]:
    """``n`` rollouts with seeds ``seed, seed + 1, ...`` in one environment from ``env_factory()``.

    ``progress`` is called with each finished record. The environment is closed afterwards if it can be.
    """
    if n < 1:
        raise ConfigurationError(f"need at least one rollout, got n={n}")
    env = env_factory()
    records: list[RolloutRecord] = []
    try:
        for i in range(n):
            rec = run_rollout(env, policy, seed + i, index=i, config=config, force_fn=force_fn, obs_fn=obs_fn)
            records.append(rec)
            log.info("rollout %d/%d seed %d: %s", i + 1, n, rec.seed, "success" if rec.success else rec.failure)
            if progress is not None:
                progress(rec)
    finally:
        close = getattr(env, "close", None)
        if callable(close):
            with contextlib.suppress(Exception):
                close()
    return records


@dataclass
class EvalSummary:
    """Success rate (NaN for no rollouts) with its 95 % Wilson interval, W1 to the demonstrations (N; None
    without demos or force samples): :mod:`farm_core.eval.metrics`."""

    n: int
    successes: int
    success_rate: float
    ci95: tuple[float, float]
    w1_n: float | None
    failures: dict[str, int] = field(default_factory=dict)
    rollouts: list[dict[str, Any]] = field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        return {
            "n": self.n,
            "successes": self.successes,
            "success_rate": self.success_rate,
            "ci95": list(self.ci95),
            "w1_n": self.w1_n,
            "failures": dict(self.failures),
            "rollouts": list(self.rollouts),
        }


def summarize(records: Sequence[RolloutRecord], demo_forces: Sequence[npt.ArrayLike] | None = None) -> EvalSummary:
    """Summarise rollouts; W1 uses every rollout's force trace against ``demo_forces`` (one per demo)."""
    outcomes = [r.success for r in records]
    rate, ci = success_rate(outcomes)
    failures: dict[str, int] = {}
    for r in records:
        if not r.success:
            key = (r.failure or "unknown").split(":")[0]
            failures[key] = failures.get(key, 0) + 1
    w1 = w1_equal_mass(demo_forces, [r.force_n for r in records]) if demo_forces is not None else None
    return EvalSummary(
        n=len(records),
        successes=sum(outcomes),
        success_rate=math.nan if rate is None else rate,  # a float column in the experiment's tables
        ci95=ci,
        w1_n=w1,
        failures=failures,
        rollouts=[r.summary() for r in records],
    )
