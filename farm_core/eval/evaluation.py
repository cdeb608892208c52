"""Evaluating a policy: rollouts, their summary (success rate with its Wilson interval, the equal-mass W1
distance to the demonstrations' forces) and the evaluation folder (``farm eval``'s result).

:func:`evaluate_policy` runs the rollouts (:func:`farm_core.eval.rollouts.run_rollouts`) in a task
environment (``sim.tasks.env.TaskEnv`` behind :class:`~farm_core.eval.actions.VariantActionEnv`, one action
per dataset step, observations through :class:`~farm_core.eval.observation.PolicyObservationAdapter`) and
writes traces and ECDF plots.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from farm_core.atomic_files import write_json_atomic
from farm_core.errors import ConfigurationError
from farm_core.eval.checkpoints import CheckpointInfo
from farm_core.eval.demos import DemoContext
from farm_core.eval.observation import Obs
from farm_core.eval.records import RolloutRecord
from farm_core.eval.report import write_evaluation
from farm_core.eval.rollouts import ForceFn, RolloutConfig, RolloutEnv, default_force, run_rollouts, summarize


def write_json(path: Path, doc: Any) -> None:
    """Atomic, synced JSON write (:func:`farm_core.atomic_files.write_json_atomic`): ``evaluation.json``, or
    an experiment's stage marker or manifest, is whole after a power cut, so a resumed run never takes a
    finished stage for an unfinished one."""
    path.parent.mkdir(parents=True, exist_ok=True)
    write_json_atomic(path, doc, indent=1, allow_nan=True, default=str)


@dataclass
class EvaluationResult:
    """What ``farm eval`` reports (:meth:`to_dict` is its JSON)."""

    task: str
    variant: str
    n: int
    seed: int
    success_rate: float
    ci95: tuple[float, float]
    w1_n: float | None
    w1_reason: str | None
    outcomes: list[dict[str, Any]]
    failures: dict[str, int]
    out: Path | None
    extra: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        d: dict[str, Any] = {
            "task": self.task,
            "variant": self.variant,
            "n": self.n,
            "seed": self.seed,
            "success_rate": self.success_rate,
            "ci95": list(self.ci95),
            "w1_n": self.w1_n,
            "outcomes": self.outcomes,
            "failures": self.failures,
            "out": str(self.out) if self.out is not None else None,
        }
        if self.w1_n is None:
            d["w1_reason"] = self.w1_reason
        d.update(self.extra)
        return d


def outcome_dict(rec: RolloutRecord) -> dict[str, Any]:
    """One rollout's outcome as ``farm eval`` reports it."""
    return {
        "index": rec.index,
        "seed": rec.seed,
        "success": rec.success,
        "failure": rec.failure,
        "peak_force_n": rec.peak_force_n,
        "duration_s": rec.duration_s,
        "steps": rec.steps,
        "wall_s": round(rec.wall_s, 3),
    }


def evaluate_policy(
    env_factory: Callable[[], RolloutEnv],
    policy: Any,
    *,
    task: str,
    variant: str,
    n: int,
    seed: int,
    obs_fn: Callable[[Obs], dict[str, np.ndarray]],
    rollout_config: RolloutConfig,
    demos: DemoContext | None = None,
    force_fn: ForceFn = default_force,
    out_dir: str | Path | None = None,
    plots: bool = True,
    progress: Callable[[RolloutRecord], None] | None = None,
) -> EvaluationResult:
    """``n`` rollouts (seeds ``seed..seed+n-1``), their summary, and with ``out_dir`` the evaluation folder
    (:func:`farm_core.eval.report.write_evaluation`: per-rollout JSON/CSV/PNG traces, ``force_ecdf.png``,
    ``summary.json``) plus ``evaluation.json`` (this result). ``force_fn`` measures the rollout force
    (default: the environment's pad force); it must measure what the demonstrations' forces measured."""
    records = run_rollouts(
        env_factory, policy, n, seed, config=rollout_config, force_fn=force_fn, progress=progress, obs_fn=obs_fn
    )
    return evaluation_result(records, task=task, variant=variant, seed=seed, demos=demos, out_dir=out_dir, plots=plots)


def evaluation_result(
    records: Sequence[RolloutRecord],
    *,
    task: str,
    variant: str,
    seed: int,
    demos: DemoContext | None = None,
    out_dir: str | Path | None = None,
    plots: bool = True,
) -> EvaluationResult:
    """Summarise finished rollouts (success rate, Wilson interval, W1 to ``demos``) and, with ``out_dir``,
    write the evaluation folder (see :func:`evaluate_policy`)."""
    demo_forces = demos.forces if demos is not None and demos.forces else None
    if out_dir is not None:
        summary = write_evaluation(records, out_dir, demo_forces=demo_forces, label=variant, plots=plots)
    else:
        summary = summarize(records, demo_forces)
    reason: str | None = None
    if summary.w1_n is None:
        if demo_forces is None:
            reason = demos.reason if demos is not None and demos.reason else "no demonstration forces"
        else:
            reason = "the rollouts recorded no force samples"
    result = EvaluationResult(
        task=task,
        variant=variant,
        n=summary.n,
        seed=seed,
        success_rate=summary.success_rate,
        ci95=summary.ci95,
        w1_n=summary.w1_n,
        w1_reason=reason,
        outcomes=[outcome_dict(r) for r in records],
        failures=summary.failures,
        out=Path(out_dir) if out_dir is not None else None,
    )
    if out_dir is not None:
        write_json(Path(out_dir) / "evaluation.json", result.to_dict())
    return result


def rollout_config_for(info: CheckpointInfo, dt_s: float, max_duration_s: float | None) -> RolloutConfig:
    """Horizons of the checkpoint, the dataset step, and a step cap from ``max_duration_s`` (None: 10 min)."""
    cap_s = 600.0 if max_duration_s is None else max_duration_s
    if cap_s <= 0:
        raise ConfigurationError(f"max duration must be > 0 s, got {cap_s}")
    return RolloutConfig(
        n_obs_steps=info.n_obs_steps,
        n_action_steps=info.n_action_steps,
        max_steps=max(1, math.ceil(cap_s / dt_s - 1e-9)),
        dt_s=dt_s,
    )
