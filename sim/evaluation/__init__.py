"""Policy evaluation in simulation: ``farm eval``'s rollouts of a checkpoint on a task (environment steps or
the policy runner in stepped mode), one checkpoint episode for ``farm sim run``, and the experiment's
simulation backend."""

from __future__ import annotations

from sim.evaluation.backend import SimBackend
from sim.evaluation.checkpoint import MODES, evaluate_checkpoint
from sim.evaluation.env import ENV_SCHEME, SimEvalEnv, make_env_factory
from sim.evaluation.policy_episode import run_checkpoint_episode
from sim.evaluation.runner import RunnerRollouts, run_runner_rollouts

__all__ = [
    "ENV_SCHEME",
    "MODES",
    "RunnerRollouts",
    "SimBackend",
    "SimEvalEnv",
    "evaluate_checkpoint",
    "make_env_factory",
    "run_checkpoint_episode",
    "run_runner_rollouts",
]
