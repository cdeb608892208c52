"""Datasets (``/datasets``): a build job (``farm dataset build``) over saved episodes, in a worker process.

Files live under the data directory::

    datasets/<D>/episodes/<E> -> ...      the build's input (symlinks); datasets/<D>/dataset: the output
"""

from __future__ import annotations

import threading
from collections.abc import Sequence
from pathlib import Path

from sqlalchemy import select
from sqlalchemy.orm import Session

from app.db.models import Dataset, DatasetStatus, DemoSession, Episode, EpisodeStatus, Job, JobKind, JobStatus
from app.db.session import Database
from app.services.audit import add_audit
from app.services.errors import InvalidRequestError, NotFoundError
from app.services.jobs import JobLive, JobManager
from farm_core.datasets.schema import check_variant


class DatasetService:
    """See the module docstring; ``trash_lock`` is the episodes' (see :class:`app.services.episodes.EpisodeService`)."""

    def __init__(
        self, db: Database, job_manager: JobManager, data_dir: Path, python: str, trash_lock: threading.Lock
    ) -> None:
        self.db = db
        self.job_manager = job_manager
        self.data_dir = data_dir
        self.python = python
        self._trash_lock = trash_lock
        job_manager.finishers[JobKind.dataset_build] = self._finish_dataset_build

    def build_dataset(
        self,
        actor: str,
        name: str,
        variant: str,
        episode_ids: Sequence[int] | None,
        session_id: int | None,
        only_successful: bool,
    ) -> Dataset:
        """Create the dataset row and queue its build job (``farm dataset build``) in a worker process."""
        check_variant(variant)
        with self._trash_lock, self.db.session() as s:
            q = select(Episode).where(Episode.status == EpisodeStatus.saved, Episode.deleted_at.is_(None))
            if episode_ids and session_id is not None:
                raise InvalidRequestError("give episode_ids or session_id, not both")
            if episode_ids:
                q = q.where(Episode.id.in_(list(episode_ids)))
            elif session_id is not None:
                if s.get(DemoSession, session_id) is None:
                    raise NotFoundError(f"session {session_id} does not exist")
                q = q.where(Episode.session_id == session_id)
            else:
                raise InvalidRequestError("name the episodes: give episode_ids or session_id")
            if only_successful:
                q = q.where(Episode.success.is_(True))
            episodes = list(s.scalars(q.order_by(Episode.id)))
            if episode_ids:
                missing = sorted(set(episode_ids) - {e.id for e in episodes})
                if missing:
                    raise InvalidRequestError(
                        f"episodes {missing} are not saved episodes (missing, deleted, unsaved or unlabelled)"
                    )
            if not episodes:
                raise InvalidRequestError("no saved episodes match; record and save (and label) episodes first")
            tasks = {s.get(DemoSession, e.session_id).task_id for e in episodes}  # type: ignore[union-attr]
            if len(tasks) != 1:
                raise InvalidRequestError("the episodes belong to different tasks; build one dataset per task")
            ds = Dataset(name=name, variant=variant, task_id=tasks.pop(), status=DatasetStatus.building)
            ds.episodes = episodes
            s.add(ds)
            s.flush()
            root = self.data_dir / "datasets" / str(ds.id)
            staging = root / "episodes"
            staging.mkdir(parents=True, exist_ok=True)
            for e in episodes:
                link = staging / f"episode-{e.id}"
                if e.path and not link.exists():
                    link.symlink_to(Path(e.path).resolve(), target_is_directory=True)
            out = root / "dataset"
            ds.path = str(out)
            job = Job(
                kind=JobKind.dataset_build,
                dataset_id=ds.id,
                params={"variant": variant, "episodes": [e.id for e in episodes]},
                command=[
                    self.python,
                    "-m",
                    "app.cli.main",
                    "dataset",
                    "build",
                    "--variant",
                    variant,
                    "--episodes",
                    str(staging),
                    "--out",
                    str(out),
                    "--json",
                ],
                out_dir=str(root),
            )
            s.add(job)
            s.flush()
            add_audit(s, actor, "dataset.build", "dataset", ds.id, {"job_id": job.id})
            job_id = job.id
        self.job_manager.submit(job_id)
        return self.get_dataset(ds.id)

    def _finish_dataset_build(self, s: Session, job: Job, live: JobLive) -> None:
        ds = s.get(Dataset, job.dataset_id) if job.dataset_id else None
        if ds is None:
            return
        if job.status == JobStatus.succeeded:
            ds.status = DatasetStatus.ready
            result = dict(job.result)
            stats = result.get("statistics") or result.get("stats") or {}
            ds.statistics = {"summary": {k: v for k, v in result.items() if k not in ("stats", "statistics")}}
            if stats:
                ds.statistics["features"] = stats
            if isinstance(result.get("path"), str):
                ds.path = result["path"]
            ds.error = None
        else:
            ds.status = DatasetStatus.failed
            ds.error = job.error or f"build job {job.status}"

    def list_datasets(self, limit: int, offset: int) -> list[Dataset]:
        with self.db.session() as s:
            return list(s.scalars(select(Dataset).order_by(Dataset.id.desc()).limit(limit).offset(offset)).unique())

    def get_dataset(self, dataset_id: int) -> Dataset:
        with self.db.session() as s:
            ds = s.get(Dataset, dataset_id)
            if ds is None:
                raise NotFoundError(f"dataset {dataset_id} does not exist")
            _ = [e.id for e in ds.episodes]  # load while the session is open
            return ds

    def dataset_job_id(self, dataset_id: int) -> int | None:
        with self.db.session() as s:
            return s.scalar(
                select(Job.id)
                .where(Job.dataset_id == dataset_id, Job.kind == JobKind.dataset_build)
                .order_by(Job.id.desc())
            )
