"""Jobs (``/jobs``): training jobs (``farm train`` in a worker process) and the dataset builds, listed,
read and cancelled. :class:`app.services.jobs.JobManager` runs the worker processes.

Files live under the data directory::

    jobs/<J>/                             a training job's output and job.log
"""

from __future__ import annotations

from pathlib import Path

from sqlalchemy import select
from sqlalchemy.orm import Session

from app.db.models import Dataset, DatasetStatus, Job, JobKind
from app.db.session import Database
from app.services.audit import AuditLog, add_audit
from app.services.errors import ConflictError, InvalidRequestError, NotFoundError
from app.services.jobs import JobLive, JobManager, register_checkpoints
from farm_core.datasets.schema import check_variant


class JobService:
    """See the module docstring; a finished training job registers its checkpoints."""

    def __init__(self, db: Database, job_manager: JobManager, audit: AuditLog, data_dir: Path, python: str) -> None:
        self.db = db
        self.job_manager = job_manager
        self.audit = audit
        self.data_dir = data_dir
        self.python = python
        job_manager.finishers[JobKind.train] = self._finish_training

    def create_training_job(
        self, actor: str, dataset_id: int, variant: str | None, preset: str, steps: int | None
    ) -> Job:
        with self.db.session() as s:
            ds = s.get(Dataset, dataset_id)
            if ds is None:
                raise NotFoundError(f"dataset {dataset_id} does not exist")
            if ds.status != DatasetStatus.ready or not ds.path:
                raise ConflictError(f"dataset {dataset_id} is {ds.status}; train once its build has succeeded")
            v = check_variant(variant or ds.variant)
            if v != ds.variant:
                raise InvalidRequestError(
                    f"dataset {dataset_id} is a '{ds.variant}' dataset: train variant '{ds.variant}' on it, "
                    f"or build a '{v}' dataset"
                )
            job = Job(kind=JobKind.train, dataset_id=ds.id, params={"variant": v, "preset": preset, "steps": steps})
            s.add(job)
            s.flush()
            out = self.data_dir / "jobs" / str(job.id)
            job.out_dir = str(out)
            job.params = {**job.params, "metrics_file": str(out / "metrics.jsonl")}
            cmd = [
                self.python,
                "-m",
                "app.cli.main",
                "train",
                "--variant",
                v,
                "--dataset",
                ds.path,
                "--out",
                str(out),
                "--preset",
                preset,
                "--json",
            ]
            if steps is not None:
                cmd[-1:-1] = ["--steps", str(steps)]
            job.command = cmd
            add_audit(s, actor, "training.create", "job", job.id)
            job_id = job.id
        self.job_manager.submit(job_id)
        return self.get_job(job_id)

    def _finish_training(self, s: Session, job: Job, live: JobLive) -> None:
        register_checkpoints(s, job, live)

    def list_jobs(self, kind: str | None, limit: int, offset: int) -> list[Job]:
        with self.db.session() as s:
            q = select(Job)
            if kind:
                q = q.where(Job.kind == kind)
            return list(s.scalars(q.order_by(Job.id.desc()).limit(limit).offset(offset)))

    def get_job(self, job_id: int, kind: str | None = None) -> Job:
        with self.db.session() as s:
            job = s.get(Job, job_id)
            if job is None or (kind is not None and job.kind != kind):
                raise NotFoundError(f"job {job_id} does not exist")
            return job

    def cancel_job(self, actor: str, job_id: int, kind: str | None = None) -> Job:
        self.get_job(job_id, kind)
        self.job_manager.cancel(job_id)
        self.audit.record(actor, "job.cancel", "job", job_id)
        return self.get_job(job_id)
