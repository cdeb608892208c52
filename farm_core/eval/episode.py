"""The one episode loop: an agent acting in a Gymnasium-style environment until the episode ends.

Every episode in the project runs through :class:`EpisodeLoop` (in the spirit of diffusion_policy's env
runners): scripted expert demonstrations recorded by ``farm record`` and by the lab, the lab's expert
rollouts, ``farm sim run``, the stream benchmark's demonstration and ``farm eval``'s rollouts of a chunk
policy (:func:`farm_core.eval.rollouts.run_rollout`).

One step: ``action = agent.act(obs, info)``, every hook's :meth:`EpisodeHook.before_step`,
``env.step(action)``, every hook's :meth:`EpisodeHook.after_step`. Before each step the loop ends the
episode when the environment terminated or truncated it, when the stop signal is set (``stopped``),
after ``max_steps`` steps, or once ``max_time_s`` of the environment's time (``info["time_s"]``, else
``info["t_s"]``, counted from the reset) has passed (``timed_out``). An exception of a type in ``catch``
(a safety stop, say) ends the episode too and is kept in :attr:`EpisodeRun.error`.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Generic, Protocol, TypeVar

import numpy as np
import numpy.typing as npt

from farm_core.errors import ConfigurationError

Obs = dict[str, Any]
Info = dict[str, Any]

#: info keys tried, in order, for the environment's time (s)
TIME_KEYS = ("time_s", "t_s")
#: slack on the time limit (s): an episode cut "after 2 s" of 0.04 s steps ends at 2.0, not 2.04
TIME_LIMIT_SLACK_S = 1e-9


class EpisodeEnv(Protocol):
    """A Gymnasium-style environment."""

    def reset(self, *, seed: int | None = None) -> tuple[Any, Info]: ...

    def step(self, action: Any) -> tuple[Any, float, bool, bool, Info]: ...


EnvT = TypeVar("EnvT", bound=EpisodeEnv)
EnvT_contra = TypeVar("EnvT_contra", contravariant=True)


class Agent(Protocol[EnvT_contra]):
    """What acts: a scripted expert, a chunk policy's action queue. ``reset`` starts an episode on the
    environment (already reset) from its first observation."""

    def reset(self, env: EnvT_contra, obs: Any) -> None: ...

    def act(self, obs: Any, info: Info) -> npt.NDArray[np.float64]: ...


class StopFlag(Protocol):
    """A stop signal (``threading.Event`` is one)."""

    def is_set(self) -> bool: ...


class EpisodeHook:
    """Per-episode and per-step callbacks; override what you need (the defaults do nothing)."""

    def on_reset(self, obs: Any, info: Info) -> None:
        """After ``env.reset`` and ``agent.reset``."""

    def before_step(self, action: npt.NDArray[np.float64]) -> None:
        """With the agent's action, before ``env.step``."""

    def after_step(self, obs: Any, info: Info) -> None:
        """With the step's observation and info."""


@dataclass(frozen=True)
class EpisodeLimits:
    """When the loop ends an episode the environment has not ended: ``max_time_s`` of environment time
    after the reset, ``max_steps`` steps (None: no limit)."""

    max_time_s: float | None = None
    max_steps: int | None = None

    def __post_init__(self) -> None:
        if self.max_steps is not None and self.max_steps < 1:
            raise ConfigurationError(f"EpisodeLimits: max_steps must be >= 1, got {self.max_steps}")


@dataclass
class EpisodeRun:
    """How an episode went: the last observation and info, the steps taken, and what ended it."""

    seed: int | None
    obs: Any
    info: Info
    steps: int = 0
    terminated: bool = False
    truncated: bool = False
    #: the stop signal ended it
    stopped: bool = False
    #: ``max_time_s`` ended it
    timed_out: bool = False
    #: ``max_steps`` ended it
    step_limited: bool = False
    #: the exception (of a type in ``catch``) that ended it
    error: BaseException | None = None
    #: host time :meth:`EpisodeLoop.run` took (s; the reset not included)
    wall_s: float = 0.0
    start_time_s: float = 0.0

    @property
    def done(self) -> bool:
        """The environment ended the episode (terminated or truncated)."""
        return self.terminated or self.truncated

    @property
    def duration_s(self) -> float:
        """Environment time from the reset to the end (s; 0 when the environment gives no time)."""
        t = info_time_s(self.info)
        return 0.0 if t is None else t - self.start_time_s


def info_time_s(info: Info) -> float | None:
    """The environment's time in ``info`` (:data:`TIME_KEYS`), or None."""
    for key in TIME_KEYS:
        value = info.get(key)
        if value is not None:
            a = np.asarray(value, dtype=np.float64)
            if a.size == 1:
                return float(a.reshape(()))
    return None


class EpisodeLoop(Generic[EnvT]):
    """Runs episodes of ``agent`` in ``env`` (see the module docstring).

    :meth:`start` resets the environment and the agent (what is to record the episode can start after
    it, as the recorder does), :meth:`run` steps until the episode ends; :func:`run_episode` does both.
    """

    def __init__(
        self,
        env: EnvT,
        agent: Agent[EnvT],
        hooks: Sequence[EpisodeHook] = (),
        limits: EpisodeLimits | None = None,
        stop: StopFlag | None = None,
        catch: tuple[type[BaseException], ...] = (),
    ) -> None:
        self.env = env
        self.agent = agent
        self.hooks = list(hooks)
        self.limits = limits or EpisodeLimits()
        self.stop = stop
        self.catch = catch
        self.episode: EpisodeRun | None = None

    def start(self, seed: int | None) -> EpisodeRun:
        """Reset the environment (``seed``) and the agent; the episode to :meth:`run`."""
        obs, info = self.env.reset(seed=seed)
        self.agent.reset(self.env, obs)
        for hook in self.hooks:
            hook.on_reset(obs, info)
        t0 = info_time_s(info)
        if self.limits.max_time_s is not None and t0 is None:
            raise ConfigurationError("a time limit needs an environment whose info holds 'time_s' or 't_s'")
        self.episode = EpisodeRun(seed=seed, obs=obs, info=info, start_time_s=t0 or 0.0)
        return self.episode

    def _should_end(self, ep: EpisodeRun) -> bool:
        if ep.done:
            return True
        if self.stop is not None and self.stop.is_set():
            ep.stopped = True
            return True
        lim = self.limits
        if lim.max_steps is not None and ep.steps >= lim.max_steps:
            ep.step_limited = True
            return True
        if lim.max_time_s is not None and ep.duration_s >= lim.max_time_s - TIME_LIMIT_SLACK_S:
            ep.timed_out = True
            return True
        return False

    def _step(self, ep: EpisodeRun) -> None:
        action = self.agent.act(ep.obs, ep.info)
        for hook in self.hooks:
            hook.before_step(action)
        obs, _reward, terminated, truncated, info = self.env.step(action)
        ep.obs, ep.info, ep.steps = obs, info, ep.steps + 1
        ep.terminated, ep.truncated = bool(terminated), bool(truncated)
        for hook in self.hooks:
            hook.after_step(obs, info)

    def run(self) -> EpisodeRun:
        """Step the started episode until it ends; returns it."""
        ep = self.episode
        if ep is None:
            raise ConfigurationError("EpisodeLoop.run before start(seed)")
        wall0 = time.perf_counter()
        try:
            while not self._should_end(ep):
                self._step(ep)
        except self.catch as err:
            ep.error = err
        ep.wall_s = time.perf_counter() - wall0
        return ep


def run_episode(
    env: EnvT,
    agent: Agent[EnvT],
    seed: int | None,
    hooks: Sequence[EpisodeHook] = (),
    limits: EpisodeLimits | None = None,
    stop: StopFlag | None = None,
    catch: tuple[type[BaseException], ...] = (),
) -> EpisodeRun:
    """One episode of ``agent`` in ``env`` from ``env.reset(seed=seed)`` (see :class:`EpisodeLoop`)."""
    loop = EpisodeLoop(env, agent, hooks, limits, stop, catch)
    loop.start(seed)
    return loop.run()
