"""Deployment runs (``/runs``, ``/rollouts``): rollouts of a policy through the rig runtime, their labels,
and the paper's metrics (success rate with a Wilson interval, W1 against the demonstrations' force).

Files live under the data directory::

    runs/<R>/                             a deployment run's rollout files
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from sqlalchemy import select
from sqlalchemy.orm import Session

from app.db.base import utcnow
from app.db.models import Checkpoint, Dataset, DeploymentRun, Job, Outcome, Rollout, RunStatus
from app.db.session import Database
from app.services.activities import RolloutRequest, RolloutResult
from app.services.audit import AuditLog, add_audit
from app.services.checkpoints import CheckpointService
from app.services.errors import ConflictError, InvalidRequestError, NotFoundError
from app.services.rig_runtime import RigRuntime
from app.services.sessions import find_task
from farm_core.errors import DataError
from farm_core.eval.metrics import success_rate, w1_equal_mass
from sim.tasks.registry import EXPERT_POLICIES

log = logging.getLogger(__name__)

POLICIES = ("checkpoint", *EXPERT_POLICIES)


@dataclass(frozen=True)
class RunMetrics:
    run_id: int
    n_rollouts: int
    n_labelled: int
    n_success: int
    success_rate: float | None
    ci95: tuple[float, float]
    w1_n: float | None
    failures: dict[str, int]


class RunService:
    """See the module docstring."""

    def __init__(
        self, db: Database, runtime: RigRuntime, audit: AuditLog, checkpoints: CheckpointService, data_dir: Path
    ) -> None:
        self.db = db
        self.runtime = runtime
        self.audit = audit
        self.checkpoints = checkpoints
        self.data_dir = data_dir

    def fail_interrupted(self, s: Session) -> list[int]:
        """Runs still 'running' (the server stopped meanwhile) fail; returns their ids."""
        out: list[int] = []
        for run in s.scalars(select(DeploymentRun).where(DeploymentRun.status == RunStatus.running)):
            run.status = RunStatus.failed
            run.error = "the server stopped during the run"
            run.finished_at = utcnow()
            out.append(run.id)
        return out

    def create_run(
        self,
        actor: str,
        name: str,
        task: str,
        policy: str,
        checkpoint_id: int | None,
        n_rollouts: int,
        seed: int,
        max_duration_s: float | None = None,
    ) -> DeploymentRun:
        if policy not in POLICIES:
            raise InvalidRequestError(f"unknown policy '{policy}' (expected one of {', '.join(POLICIES)})")
        with self.db.session() as s:
            find_task(s, task)
            if policy == "checkpoint":
                if checkpoint_id is None:
                    raise InvalidRequestError("policy 'checkpoint' needs checkpoint_id")
                if s.get(Checkpoint, checkpoint_id) is None:
                    raise NotFoundError(f"checkpoint {checkpoint_id} does not exist")
            elif checkpoint_id is not None:
                raise InvalidRequestError(f"policy '{policy}' takes no checkpoint_id")
            run = DeploymentRun(
                name=name,
                task=task,
                policy=policy,
                checkpoint_id=checkpoint_id,
                n_rollouts=n_rollouts,
                seed=seed,
                max_duration_s=max_duration_s,
            )
            s.add(run)
            s.flush()
            add_audit(s, actor, "run.create", "run", run.id)
            return run

    def list_runs(self, limit: int, offset: int) -> list[DeploymentRun]:
        with self.db.session() as s:
            return list(s.scalars(select(DeploymentRun).order_by(DeploymentRun.id.desc()).limit(limit).offset(offset)))

    def get_run(self, run_id: int) -> DeploymentRun:
        with self.db.session() as s:
            run = s.get(DeploymentRun, run_id)
            if run is None:
                raise NotFoundError(f"deployment run {run_id} does not exist")
            return run

    def start_run(self, actor: str, run_id: int) -> DeploymentRun:
        with self.db.session() as s:
            run = s.get(DeploymentRun, run_id)
            if run is None:
                raise NotFoundError(f"deployment run {run_id} does not exist")
            if run.status != RunStatus.created:
                raise ConflictError(f"deployment run {run_id} is {run.status}; create a new run to roll out again")
            ck = s.get(Checkpoint, run.checkpoint_id) if run.checkpoint_id else None
            request = RolloutRequest(
                run_id=run.id,
                task=run.task,
                policy=run.policy,
                checkpoint_path=self.checkpoints.folder_of(ck) if ck else None,
                n_rollouts=run.n_rollouts,
                seed=run.seed,
                out_dir=self.data_dir / "runs" / str(run.id),
                max_duration_s=run.max_duration_s,
            )
        demo = self._demo_traces(run_id)
        self.runtime.start_rollouts(
            request,
            on_rollout=lambda r: self._on_rollout(run_id, r, demo),
            on_finished=self._on_run_finished,
        )
        with self.db.session() as s:
            run = s.get(DeploymentRun, run_id)
            assert run is not None
            if run.status == RunStatus.created:
                run.status = RunStatus.running
                run.started_at = utcnow()
            add_audit(s, actor, "run.start", "run", run_id)
        return self.get_run(run_id)

    def _on_rollout(self, run_id: int, r: RolloutResult, demo: list[list[float]] | None) -> None:
        w1 = r.w1_n
        if w1 is None and demo:
            try:
                w1 = w1_equal_mass(demo, [r.force_trace_n])
            except DataError as err:  # the rollout is kept; only its W1 is unknown
                log.warning("rollout %d of run %d: no W1 (%s)", r.index, run_id, err)
        with self.db.session() as s:
            outcome = None if r.success is None else (Outcome.success if r.success else Outcome.failure)
            s.add(
                Rollout(
                    run_id=run_id,
                    index=r.index,
                    seed=r.seed,
                    outcome_auto=outcome,
                    failure=r.failure,
                    peak_force_n=r.peak_force_n,
                    duration_s=r.duration_s,
                    force_trace=[float(x) for x in r.force_trace_n],
                    w1_n=w1,
                    path=r.path,
                )
            )

    def _on_run_finished(self, run_id: int, status: str, error: str | None) -> None:
        with self.db.session() as s:
            run = s.get(DeploymentRun, run_id)
            if run is None:
                return
            run.status = status
            run.error = error
            run.finished_at = utcnow()
            add_audit(s, "runtime", f"run.{status}", "run", run_id)

    def stop_run(self, actor: str, run_id: int) -> DeploymentRun:
        run = self.get_run(run_id)
        if run.status != RunStatus.running:
            raise ConflictError(f"deployment run {run_id} is {run.status}, not running")
        self.runtime.stop_rollouts(run_id)
        self.audit.record(actor, "run.stop", "run", run_id)
        return self.get_run(run_id)

    def list_rollouts(self, run_id: int) -> list[Rollout]:
        self.get_run(run_id)
        with self.db.session() as s:
            return list(s.scalars(select(Rollout).where(Rollout.run_id == run_id).order_by(Rollout.index)))

    def get_rollout(self, rollout_id: int) -> Rollout:
        with self.db.session() as s:
            r = s.get(Rollout, rollout_id)
            if r is None:
                raise NotFoundError(f"rollout {rollout_id} does not exist")
            return r

    def label_rollout(
        self, actor: str, rollout_id: int, outcome: str | None, notes: str | None, failure: str | None = None
    ) -> Rollout:
        """The operator's label: ``outcome`` (success, failure or None for the automatic one), an optional
        ``notes`` and, for a failure, its kind (``crushed``, ``slipped``, ``missed``, ``timeout``, ``other``)."""
        if failure is not None and outcome != Outcome.failure:
            raise InvalidRequestError("a failure kind goes with outcome 'failure' only")
        with self.db.session() as s:
            r = s.get(Rollout, rollout_id)
            if r is None:
                raise NotFoundError(f"rollout {rollout_id} does not exist")
            r.outcome_manual = outcome
            if failure is not None:
                r.failure = failure
            if notes is not None:
                r.notes = notes
            add_audit(s, actor, "rollout.label", "rollout", r.id, {"outcome": outcome, "failure": failure})
            return r

    def operator_status(self, run_id: int) -> dict[str, Any]:
        """Where the run stands on a hardware rig (phase, rollout index, message, the last rollout's end)."""
        from app.services.hardware_deployment import DESK

        self.get_run(run_id)
        return DESK.status(run_id)

    def scene_ready(self, actor: str, run_id: int) -> dict[str, Any]:
        """The operator reset the scene: the run's waiting rollout starts (409 when none waits)."""
        from app.services.hardware_deployment import DESK

        self.get_run(run_id)
        DESK.scene_ready(run_id)
        self.audit.record(actor, "run.scene_ready", "run", run_id)
        return DESK.status(run_id)

    def end_rollout(self, actor: str, run_id: int) -> dict[str, Any]:
        """The operator ends the run's running rollout (409 when none runs); the run goes on."""
        from app.services.hardware_deployment import DESK

        self.get_run(run_id)
        DESK.end_rollout(run_id)
        self.audit.record(actor, "run.end_rollout", "run", run_id)
        return DESK.status(run_id)

    def run_metrics(self, run_id: int) -> RunMetrics:
        """Success rate (manual label over automatic outcome) with a 95 % Wilson interval, and W1 (N)."""
        rollouts = self.list_rollouts(run_id)
        labelled = [r for r in rollouts if r.outcome is not None]
        rate, ci95 = success_rate([r.outcome == Outcome.success for r in labelled])
        failures: dict[str, int] = {}
        for r in labelled:
            if r.outcome == Outcome.failure:
                key = r.failure or "unspecified"
                failures[key] = failures.get(key, 0) + 1
        demo = self._demo_traces(run_id)
        w1 = w1_equal_mass(demo, [r.force_trace for r in rollouts]) if demo else None
        return RunMetrics(
            run_id=run_id,
            n_rollouts=len(rollouts),
            n_labelled=len(labelled),
            n_success=sum(1 for r in labelled if r.outcome == Outcome.success),
            success_rate=rate,
            ci95=ci95,
            w1_n=w1,
            failures=failures,
        )

    def _demo_traces(self, run_id: int) -> list[list[float]] | None:
        """Normal-force traces of the demonstrations behind the run's checkpoint (from its dataset)."""
        with self.db.session() as s:
            run = s.get(DeploymentRun, run_id)
            if run is None or run.checkpoint_id is None:
                return None
            ck = s.get(Checkpoint, run.checkpoint_id)
            job = s.get(Job, ck.job_id) if ck and ck.job_id else None
            ds = s.get(Dataset, job.dataset_id) if job and job.dataset_id else None
            if ds is None or not ds.path:
                return None
            path = Path(ds.path)
        return dataset_force_traces(path)


def dataset_force_traces(dataset_dir: Path) -> list[list[float]] | None:
    """Per-episode ``force_z`` traces of a zarr dataset (None when it has no force in its state)."""
    store = dataset_dir / "dataset.zarr"
    if not store.exists():
        return None
    try:
        import zarr

        root: Any = zarr.open_group(str(store), mode="r")
        features = dict(root.attrs.get("features", {}))
        names = list(features.get("observation.state", {}).get("names", []))
        if "force_z" not in names:
            return None
        col = names.index("force_z")
        state: Any = np.asarray(root["data/observation.state"][:])
        ends = [int(x) for x in np.asarray(root["meta/episode_ends"][:]).ravel()]
    except Exception as err:
        log.warning("cannot read demonstration forces from %s: %s", store, err)
        return None
    traces, start = [], 0
    for end in ends:
        traces.append([float(x) for x in state[start:end, col]])
        start = end
    return traces
