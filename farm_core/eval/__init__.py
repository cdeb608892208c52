"""Evaluation: rollouts with automatic success detection, success rates with Wilson intervals,
Wasserstein-1 force matching with equal-mass weights, ECDF and force-trace plots."""

from farm_core.eval.metrics import equal_mass_samples, success_rate, w1_equal_mass, weighted_ecdf, wilson_interval
from farm_core.eval.records import RolloutRecord, load_record, save_record
from farm_core.eval.rollouts import EvalSummary, RolloutConfig, RolloutEnv, run_rollout, run_rollouts, summarize

__all__ = [
    "EvalSummary",
    "RolloutConfig",
    "RolloutEnv",
    "RolloutRecord",
    "equal_mass_samples",
    "load_record",
    "run_rollout",
    "run_rollouts",
    "save_record",
    "success_rate",
    "summarize",
    "w1_equal_mass",
    "weighted_ecdf",
    "wilson_interval",
]
