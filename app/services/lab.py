"""The lab service: database bookkeeping around the runtime and the job workers.

Route handlers call these methods; each opens its own database session and returns detached rows (their
column attributes stay loaded). The runtime's callbacks (episode ended, rollout finished) and the job
finishers write the database from their own threads.

Files live under the data directory::

    episodes/session-<S>/episode-<E>/     raw episode (MCAP + episode.json), written by the recorder
    trash/episode-<E>-<time>/             deleted episodes (restorable)
    datasets/<D>/episodes/<E> -> ...      the build's input (symlinks); datasets/<D>/dataset: the output
    jobs/<J>/                             a training job's output and job.log
    runs/<R>/                             a deployment run's rollout files
"""

from __future__ import annotations

import logging
import shutil
import sys
import threading
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from sqlalchemy import func, select
from sqlalchemy.orm import Session

from app.config import Settings
from app.db.base import utcnow
from app.db.models import (
    AuditEvent,
    Checkpoint,
    Dataset,
    DatasetStatus,
    DemoSession,
    DeploymentRun,
    Episode,
    EpisodeStatus,
    Job,
    JobKind,
    JobStatus,
    Outcome,
    Rig,
    Rollout,
    RunStatus,
    Task,
)
from app.db.session import Database
from app.services.adapters import RecordingRequest, RolloutRequest, RolloutResult
from app.services.errors import ConflictError, InvalidRequestError, NotFoundError, UnavailableError
from app.services.jobs import JobLive, JobManager, find_checkpoints, register_checkpoints
from app.services.lab_runtime import EpisodeEnd, LabRuntime
from app.services.rig_adapters import preload_policy_stack, preload_sensor_estimator, repair_interrupted_episode
from farm_core.datasets.schema import check_variant
from farm_core.errors import DataError, FarmError
from farm_core.eval.metrics import success_rate, w1_equal_mass
from farm_core.policy.shipped import is_shipped_ref, list_shipped, resolve_shipped
from sim.tasks.registry import EXPERT_POLICIES, TASKS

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


class Lab:
    """See the module docstring."""

    def __init__(
        self, settings: Settings, db: Database, runtime: LabRuntime, jobs: JobManager, python: str | None = None
    ) -> None:
        self.settings = settings
        self.db = db
        self.runtime = runtime
        self.jobs = jobs
        self.python = python or sys.executable
        self.data_dir = settings.resolved_data_dir()
        self._episode_lock = threading.Lock()
        #: taken by a delete and by a dataset build's selection, so that a delete sees every dataset that
        #: is being built from the episode and a build never selects an episode being moved to the trash
        self._trash_lock = threading.Lock()
        jobs.finishers[JobKind.dataset_build] = self._finish_dataset_build
        jobs.finishers[JobKind.train] = self._finish_training

    # -- lifecycle ---------------------------------------------------------------------------------------
    def startup(self) -> None:
        """Seed tasks, repair what a crash left behind, then connect the rig."""
        with self.db.session() as s:
            for task_name, entry in TASKS.items():
                if s.scalar(select(Task).where(Task.name == task_name)) is None:
                    s.add(Task(name=task_name, description=entry.description))
            name = "sim" if self.settings.rig == "sim" else Path(self.settings.rig).stem
            if s.scalar(select(Rig).where(Rig.name == name)) is None:
                kind = "sim" if self.settings.rig == "sim" else "hardware"
                s.add(Rig(name=name, kind=kind, spec=self.settings.rig))
        self.recover_after_crash()
        self.register_shipped_policies()
        if self.settings.preload_policy_stack:
            preload_policy_stack()
        if self.settings.connect_rig:
            self.runtime.start()
            if self.settings.preload_policy_stack and self.runtime.rig is not None:
                preload_sensor_estimator(self.runtime.rig.tactile)

    def recover_after_crash(self) -> dict[str, list[int]]:
        """Episodes still 'recording' become 'incomplete', running runs fail, orphaned jobs fail."""
        out: dict[str, list[int]] = {"episodes": [], "runs": [], "jobs": []}
        with self.db.session() as s:
            for ep in s.scalars(select(Episode).where(Episode.status == EpisodeStatus.recording)):
                if ep.path:
                    try:
                        files = repair_interrupted_episode(Path(ep.path))
                    except Exception as err:
                        log.warning("could not repair interrupted episode %s: %s", ep.id, err)
                        files = None
                    if files is not None:
                        ep.stream_stats = files.stream_stats
                        ep.duration_s = files.duration_s
                ep.status = EpisodeStatus.incomplete
                ep.ended_at = ep.ended_at or utcnow()
                ep.notes = (ep.notes + "\n" if ep.notes else "") + "interrupted: the server stopped while recording"
                out["episodes"].append(ep.id)
            for run in s.scalars(select(DeploymentRun).where(DeploymentRun.status == RunStatus.running)):
                run.status = RunStatus.failed
                run.error = "the server stopped during the run"
                run.finished_at = utcnow()
                out["runs"].append(run.id)
            if out["episodes"] or out["runs"]:
                self._audit(s, "system", "recover", detail=out)
        out["jobs"] = self.jobs.recover_orphans()
        return out

    def shutdown(self) -> None:
        self.jobs.shutdown()
        self.runtime.close()

    def _audit(
        self,
        s: Session,
        actor: str,
        action: str,
        target_type: str | None = None,
        target_id: int | None = None,
        detail: dict[str, Any] | None = None,
    ) -> None:
        s.add(AuditEvent(actor=actor, action=action, target_type=target_type, target_id=target_id, detail=detail or {}))

    def audit(self, actor: str, action: str, target_type: str | None = None, target_id: int | None = None) -> None:
        with self.db.session() as s:
            self._audit(s, actor, action, target_type, target_id)

    # -- tasks and sessions --------------------------------------------------------------------------------
    def list_tasks(self) -> list[Task]:
        with self.db.session() as s:
            return list(s.scalars(select(Task).order_by(Task.id)))

    def _task(self, s: Session, name: str) -> Task:
        task = s.scalar(select(Task).where(Task.name == name))
        if task is None:
            known = ", ".join(sorted(TASKS))
            raise InvalidRequestError(f"unknown task '{name}' (known: {known})")
        return task

    def create_session(self, actor: str, name: str, task: str, operator: str, notes: str) -> DemoSession:
        with self.db.session() as s:
            t = self._task(s, task)
            rig = s.scalar(select(Rig).order_by(Rig.id.desc()))
            row = DemoSession(name=name, task_id=t.id, rig_id=rig.id if rig else None, operator=operator, notes=notes)
            s.add(row)
            s.flush()
            self._audit(s, actor, "session.create", "session", row.id)
            s.refresh(row)
            return row

    def list_sessions(self, limit: int, offset: int) -> list[DemoSession]:
        with self.db.session() as s:
            q = select(DemoSession).order_by(DemoSession.id.desc()).limit(limit).offset(offset)
            return list(s.scalars(q).unique())

    def get_session(self, session_id: int) -> DemoSession:
        with self.db.session() as s:
            row = s.get(DemoSession, session_id)
            if row is None:
                raise NotFoundError(f"session {session_id} does not exist")
            return row

    def close_session(self, actor: str, session_id: int) -> DemoSession:
        with self.db.session() as s:
            row = s.get(DemoSession, session_id)
            if row is None:
                raise NotFoundError(f"session {session_id} does not exist")
            rec = self.runtime.snapshot()
            if rec.episode_id is not None and s.get(Episode, rec.episode_id) in row.episodes:
                raise ConflictError(f"session {session_id} is recording episode {rec.episode_id}; end it first")
            if row.closed_at is not None:
                raise ConflictError(f"session {session_id} is already closed")
            row.closed_at = utcnow()
            self._audit(s, actor, "session.close", "session", row.id)
            return row

    # -- episodes ------------------------------------------------------------------------------------------
    def start_episode(self, actor: str, session_id: int, operator: str | None, seed: int | None) -> Episode:
        """Create the episode row and start recording; a concurrent or conflicting start raises 409."""
        if not self._episode_lock.acquire(blocking=False):
            raise ConflictError("another recording is being started; only one can run at a time")
        try:
            self.runtime.require_idle()  # fail fast with the precise message, before any row is written
            with self.db.session() as s:
                sess = s.get(DemoSession, session_id)
                if sess is None:
                    raise NotFoundError(f"session {session_id} does not exist")
                if sess.closed_at is not None:
                    raise ConflictError(f"session {session_id} is closed; create a new session to record")
                index = (s.scalar(select(func.max(Episode.index)).where(Episode.session_id == session_id)) or 0) + 1
                op = operator or sess.operator
                ep = Episode(session_id=session_id, index=index, operator=op, seed=seed)
                s.add(ep)
                s.flush()
                ep.path = str(self.data_dir / "episodes" / f"session-{session_id}" / f"episode-{ep.id}")
                task_name = sess.task.name
            request = RecordingRequest(
                episode_id=ep.id,
                episode_dir=Path(ep.path),
                task=task_name,
                operator=op,
                seed=seed,
                metadata={"session_id": session_id, "episode_index": index, "rig": self.settings.rig},
            )
            try:
                self.runtime.start_recording(request, self._on_episode_end)
            except BaseException:
                with self.db.session() as s:
                    row = s.get(Episode, ep.id)
                    if row is not None:
                        s.delete(row)
                raise
            # audited once it runs: a start that failed leaves no row an id reused later would inherit
            self.audit(actor, "episode.start", "episode", ep.id)
            return ep
        finally:
            self._episode_lock.release()

    def _on_episode_end(self, end: EpisodeEnd) -> None:
        with self.db.session() as s:
            ep = s.get(Episode, end.episode_id)
            if ep is None:
                return
            ep.status = end.status
            ep.ended_at = utcnow()
            ep.stream_stats = dict(end.files.stream_stats)
            ep.duration_s = end.files.duration_s
            if end.files.path:
                ep.path = end.files.path
            if end.files.incomplete and end.status == EpisodeStatus.saved:
                ep.status = EpisodeStatus.incomplete
            self._audit(s, "runtime", f"episode.{end.status}", "episode", ep.id)

    def finish_episode(self, actor: str, episode_id: int, action: str) -> Episode:
        """``save`` / ``discard`` / ``stop`` the episode being recorded."""
        snap = self.runtime.snapshot()
        if snap.episode_id != episode_id:
            self.get_episode(episode_id)  # 404 when it does not exist
            raise ConflictError(f"episode {episode_id} is not being recorded (current: {snap.episode_id})")
        self.runtime.finish_recording(action)
        self.audit(actor, f"episode.{action}", "episode", episode_id)
        return self.get_episode(episode_id)

    def list_episodes(
        self,
        session_id: int | None,
        status: str | None,
        include_deleted: bool,
        limit: int,
        offset: int,
    ) -> list[Episode]:
        with self.db.session() as s:
            q = select(Episode)
            if session_id is not None:
                q = q.where(Episode.session_id == session_id)
            if status is not None:
                q = q.where(Episode.status == status)
            if not include_deleted:
                q = q.where(Episode.deleted_at.is_(None))
            return list(s.scalars(q.order_by(Episode.id).limit(limit).offset(offset)))

    def get_episode(self, episode_id: int) -> Episode:
        with self.db.session() as s:
            ep = s.get(Episode, episode_id)
            if ep is None:
                raise NotFoundError(f"episode {episode_id} does not exist")
            return ep

    def update_episode(self, actor: str, episode_id: int, fields: dict[str, Any]) -> Episode:
        """Set ``success`` (True/False/None) and/or ``notes``."""
        with self.db.session() as s:
            ep = s.get(Episode, episode_id)
            if ep is None:
                raise NotFoundError(f"episode {episode_id} does not exist")
            if ep.deleted_at is not None:
                raise ConflictError(f"episode {episode_id} is in the trash; restore it to label it")
            if ep.status not in (EpisodeStatus.saved, EpisodeStatus.incomplete):
                raise ConflictError(f"episode {episode_id} is {ep.status}; only saved episodes are labelled")
            if "notes" in fields and fields["notes"] is None:
                raise InvalidRequestError("notes must be text (an empty string clears them), not null")
            if "success" in fields:
                ep.success = fields["success"]
            if "notes" in fields:
                ep.notes = fields["notes"]
            self._audit(s, actor, "episode.update", "episode", ep.id, {k: v for k, v in fields.items()})
            return ep

    def delete_episode(self, actor: str, episode_id: int) -> Episode:
        """Move the episode's files to the trash and hide it; :meth:`restore_episode` undoes it. If the
        database does not take the change, the files go back where the row says they are."""
        moved: tuple[str, Path] | None = None
        try:
            with self._trash_lock, self.db.session() as s:
                ep = s.get(Episode, episode_id)
                if ep is None:
                    raise NotFoundError(f"episode {episode_id} does not exist")
                if ep.status == EpisodeStatus.recording:
                    raise ConflictError(f"episode {episode_id} is being recorded; save, discard or stop it first")
                if ep.deleted_at is not None:
                    raise ConflictError(f"episode {episode_id} is already in the trash; restore it to undo")
                building = s.scalars(
                    select(Dataset.id).where(
                        Dataset.status == DatasetStatus.building, Dataset.episodes.any(Episode.id == ep.id)
                    )
                ).all()
                if building:
                    raise ConflictError(
                        f"episode {episode_id} is being built into dataset(s) {sorted(building)}; delete it "
                        "once the build has finished"
                    )
                if ep.path and Path(ep.path).exists():
                    trash = self.data_dir / "trash" / f"episode-{ep.id}-{utcnow().strftime('%Y%m%dT%H%M%S%f')}"
                    trash.parent.mkdir(parents=True, exist_ok=True)
                    shutil.move(ep.path, trash)
                    moved = (ep.path, trash)
                    ep.trash_path = str(trash)
                ep.deleted_at = utcnow()
                self._audit(s, actor, "episode.delete", "episode", ep.id, {"trash": ep.trash_path})
                return ep
        except BaseException:
            if moved is not None:  # the commit failed: the row still points at the episode's own folder
                shutil.move(str(moved[1]), moved[0])
            raise

    def restore_episode(self, actor: str, episode_id: int) -> Episode:
        """Undo :meth:`delete_episode`: the files back from the trash, the episode listed again (if the
        database does not take the change, the files go back to the trash the row names)."""
        moved: tuple[str, str] | None = None
        try:
            with self.db.session() as s:
                ep = s.get(Episode, episode_id)
                if ep is None:
                    raise NotFoundError(f"episode {episode_id} does not exist")
                if ep.deleted_at is None:
                    raise ConflictError(f"episode {episode_id} is not in the trash")
                if ep.trash_path and ep.path:
                    if Path(ep.path).exists():
                        raise ConflictError(f"cannot restore episode {episode_id}: {ep.path} exists again")
                    if not Path(ep.trash_path).exists():
                        raise ConflictError(
                            f"cannot restore episode {episode_id}: its files are no longer in the trash "
                            f"({ep.trash_path})"
                        )
                    Path(ep.path).parent.mkdir(parents=True, exist_ok=True)
                    shutil.move(ep.trash_path, ep.path)
                    moved = (ep.trash_path, ep.path)
                ep.trash_path = None
                ep.deleted_at = None
                self._audit(s, actor, "episode.restore", "episode", ep.id)
                return ep
        except BaseException:
            if moved is not None:
                shutil.move(moved[1], moved[0])
            raise

    def episode_mcap(self, episode_id: int) -> Path:
        ep = self.get_episode(episode_id)
        if ep.deleted_at is not None:
            raise ConflictError(f"episode {episode_id} is in the trash; restore it to download")
        if not ep.path:
            raise NotFoundError(f"episode {episode_id} has no files (status {ep.status})")
        path = Path(ep.path)
        files = sorted(path.glob("*.mcap")) if path.is_dir() else ([path] if path.suffix == ".mcap" else [])
        if not files or not files[0].is_file():
            raise NotFoundError(f"episode {episode_id} has no MCAP file under {path}")
        return files[0]

    # -- datasets --------------------------------------------------------------------------------------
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
            self._audit(s, actor, "dataset.build", "dataset", ds.id, {"job_id": job.id})
            job_id = job.id
        self.jobs.submit(job_id)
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

    # -- training ---------------------------------------------------------------------------------------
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
            self._audit(s, actor, "training.create", "job", job.id)
            job_id = job.id
        self.jobs.submit(job_id)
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
        self.jobs.cancel(job_id)
        self.audit(actor, "job.cancel", "job", job_id)
        return self.get_job(job_id)

    # -- checkpoints --------------------------------------------------------------------------------------
    def list_checkpoints(self, job_id: int | None, limit: int, offset: int) -> list[Checkpoint]:
        with self.db.session() as s:
            q = select(Checkpoint)
            if job_id is not None:
                q = q.where(Checkpoint.job_id == job_id)
            return list(s.scalars(q.order_by(Checkpoint.id.desc()).limit(limit).offset(offset)))

    def get_checkpoint(self, checkpoint_id: int) -> Checkpoint:
        with self.db.session() as s:
            c = s.get(Checkpoint, checkpoint_id)
            if c is None:
                raise NotFoundError(f"checkpoint {checkpoint_id} does not exist")
            return c

    def register_checkpoint(self, actor: str, path: str, name: str | None, variant: str | None) -> Checkpoint:
        """Register a checkpoint folder trained elsewhere (safetensors + JSON config)."""
        if "\x00" in path:
            raise InvalidRequestError("checkpoint path must not contain NUL characters")
        try:
            folder = Path(path).expanduser().resolve()
            found = find_checkpoints(folder)
        except (OSError, RuntimeError) as err:  # no such user for ~name, a name too long, no permission
            raise InvalidRequestError(f"checkpoint path '{path}' cannot be read: {err}") from None
        if not found or folder not in found:
            raise InvalidRequestError(f"{folder} is not a checkpoint folder (needs *.safetensors and a JSON config)")
        if variant is not None:
            check_variant(variant)
        with self.db.session() as s:
            if s.scalar(select(Checkpoint).where(Checkpoint.path == str(folder))) is not None:
                raise ConflictError(f"checkpoint {folder} is already registered")
            c = Checkpoint(name=name or folder.name, variant=variant, path=str(folder))
            s.add(c)
            s.flush()
            self._audit(s, actor, "checkpoint.register", "checkpoint", c.id)
            return c

    def register_shipped_policies(self) -> list[Checkpoint]:
        """A checkpoint row per shipped policy (:mod:`farm_core.policy.shipped`), keyed by its ``shipped:NAME``
        path: added when missing, brought up to date when the policy changed; never duplicated."""
        try:
            shipped = list_shipped(self.settings.shipped_dir)
        except FarmError as err:
            log.warning("shipped policies not registered: %s", err)
            return []
        out: list[Checkpoint] = []
        with self.db.session() as s:
            for p in shipped:
                metrics = {
                    "shipped": True,
                    "task": p.task,
                    "size_bytes": p.size_bytes,
                    **({"training": p.training} if p.training is not None else {}),
                }
                c = s.scalar(select(Checkpoint).where(Checkpoint.path == p.ref))
                if c is None:
                    c = Checkpoint(name=p.title, variant=p.variant or None, path=p.ref, step=p.step, metrics=metrics)
                    s.add(c)
                    s.flush()
                    self._audit(s, "system", "checkpoint.register", "checkpoint", c.id, {"shipped": p.name})
                elif (c.variant, c.step, c.metrics) != (p.variant or None, p.step, metrics):
                    c.variant, c.step, c.metrics = p.variant or None, p.step, metrics
                out.append(c)
        return out

    def _checkpoint_folder(self, ck: Checkpoint) -> str:
        """The folder of a checkpoint row (a shipped policy's ``shipped:NAME`` resolved in this server's
        folder of shipped policies)."""
        if not is_shipped_ref(ck.path):
            return ck.path
        try:
            return str(resolve_shipped(ck.path, self.settings.shipped_dir))
        except FarmError as err:
            raise UnavailableError(f"checkpoint {ck.id} ({ck.name}): {err}") from None

    # -- deployment runs -------------------------------------------------------------------------------------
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
            self._task(s, task)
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
            self._audit(s, actor, "run.create", "run", run.id)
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
                checkpoint_path=self._checkpoint_folder(ck) if ck else None,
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
            self._audit(s, actor, "run.start", "run", run_id)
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
            self._audit(s, "runtime", f"run.{status}", "run", run_id)

    def stop_run(self, actor: str, run_id: int) -> DeploymentRun:
        run = self.get_run(run_id)
        if run.status != RunStatus.running:
            raise ConflictError(f"deployment run {run_id} is {run.status}, not running")
        self.runtime.stop_rollouts(run_id)
        self.audit(actor, "run.stop", "run", run_id)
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

    def label_rollout(self, actor: str, rollout_id: int, outcome: str | None, notes: str | None) -> Rollout:
        with self.db.session() as s:
            r = s.get(Rollout, rollout_id)
            if r is None:
                raise NotFoundError(f"rollout {rollout_id} does not exist")
            r.outcome_manual = outcome
            if notes is not None:
                r.notes = notes
            self._audit(s, actor, "rollout.label", "rollout", r.id, {"outcome": outcome})
            return r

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
