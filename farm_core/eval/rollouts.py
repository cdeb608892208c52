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

from farm_core.control.runner import ChunkPolicy
from farm_core.errors import ConfigurationError, DataError, SafetyError
from farm_core.eval.metrics import success_rate, w1_equal_mass
from farm_core.eval.records import RolloutRecord, peak_force

log = logging.getLogger(__name__)

Obs = dict[str, np.ndarray]
Info = dict[str, Any]

#: keys tried, in order, in ``info`` and then in the observation, for the scalar normal grip force (N, FEATS sign)
FORCE_KEYS = ("force_z_n", "normal_force_n", "force_n", "grip_force_n")
#: info keys tried, in order, for the simulated time (s)
TIME_KEYS = ("time_s", "t_s")


class TaskEnv(Protocol):
    """A Gymnasium-style task environment (see the module docstring)."""

    def reset(self, *, seed: int | None = None) -> tuple[Obs, Info]: ...

    def step(self, action: np.ndarray) -> tuple[Obs, float, bool, bool, Info]: ...


ForceFn = Callable[[Obs, Info], float | None]


def _scalar(value: Any) -> float | None:
    a = np.asarray(value, dtype=np.float64)
    return float(a) if a.ndim == 0 or a.size == 1 else None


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
    for key in TIME_KEYS:
        if key in info and info[key] is not None:
            t = _scalar(info[key])
            if t is not None:
                return t
    return step * dt_s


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


def run_rollout(
    env: TaskEnv,
    policy: ChunkPolicy,
    seed: int,
    index: int = 0,
    config: RolloutConfig | None = None,
    force_fn: ForceFn = default_force,
    obs_fn: Callable[[Obs], Obs] | None = None,
) -> RolloutRecord:
    """One rollout from ``env.reset(seed=seed)`` until terminated/truncated or ``max_steps``."""
    cfg = config or RolloutConfig()
    reset = getattr(policy, "reset", None)
    if callable(reset):
        reset()
    wall0 = time.perf_counter()
    to_policy = obs_fn or (lambda o: o)
    obs, info = env.reset(seed=seed)
    history: deque[Obs] = deque([to_policy(obs)], maxlen=cfg.n_obs_steps)
    t_s: list[float] = []
    f_n: list[float] = []

    def sample(step: int, o: Obs, inf: Info) -> None:
        f = force_fn(o, inf)
        if f is not None and math.isfinite(f):
            t_s.append(env_time_s(inf, step, cfg.dt_s))
            f_n.append(f)

    sample(0, obs, info)
    steps = 0
    terminated = truncated = False
    failure: str | None = None
    success = False
    try:
        while not (terminated or truncated) and steps < cfg.max_steps:
            chunk = np.asarray(policy.predict_chunk(_stack(history, cfg.n_obs_steps)))
            if chunk.ndim != 2:
                raise DataError(f"policy returned a chunk of shape {chunk.shape}; expected (n_actions, action_dim)")
            rows = chunk[cfg.skip_actions : cfg.skip_actions + cfg.n_action_steps]
            if rows.shape[0] == 0:
                raise DataError(
                    f"policy chunk of {chunk.shape[0]} actions leaves none after skipping {cfg.skip_actions}"
                )
            for action in rows:
                obs, _reward, terminated, truncated, info = env.step(action)
                steps += 1
                history.append(to_policy(obs))
                sample(steps, obs, info)
                if terminated or truncated or steps >= cfg.max_steps:
                    break
        success = bool(info.get("success", False))
        failure = None if success else (info.get("failure") or ("timeout" if not terminated else "unknown"))
    except SafetyError as err:
        success, failure = False, f"safety: {err}"
    duration = env_time_s(info, steps, cfg.dt_s)
    return RolloutRecord(
        index=index,
        seed=seed,
        success=success,
        failure=None if success else str(failure),
        steps=steps,
        duration_s=duration,
        wall_s=time.perf_counter() - wall0,
        peak_force_n=peak_force(f_n),
        terminated=bool(terminated),
        truncated=bool(truncated) or (not terminated and steps >= cfg.max_steps),
        force_t_s=t_s,
        force_n=f_n,
    )


def run_rollouts(
    env_factory: Callable[[], TaskEnv],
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
