"""The lab's metadata: rigs, tasks, sessions, episodes, datasets, jobs, checkpoints, runs, rollouts, tokens.

Bulk data (MCAP episodes, zarr datasets, checkpoints) lives in files under the data directory; rows keep
their paths. Statuses are short strings validated by the enums below (portable across SQLite and
PostgreSQL, no native enum types to migrate).
"""

from __future__ import annotations

from datetime import datetime
from enum import StrEnum
from typing import Any

from sqlalchemy import Column, ForeignKey, Integer, String, Table, Text, UniqueConstraint
from sqlalchemy.orm import Mapped, mapped_column, relationship

from app.db.base import Base, utcnow


class EpisodeStatus(StrEnum):
    recording = "recording"
    saved = "saved"
    discarded = "discarded"
    incomplete = "incomplete"


class JobStatus(StrEnum):
    queued = "queued"
    running = "running"
    succeeded = "succeeded"
    failed = "failed"
    cancelled = "cancelled"

    @property
    def finished(self) -> bool:
        return self in (JobStatus.succeeded, JobStatus.failed, JobStatus.cancelled)


class JobKind(StrEnum):
    train = "train"
    dataset_build = "dataset_build"


class DatasetStatus(StrEnum):
    building = "building"
    ready = "ready"
    failed = "failed"


class RunStatus(StrEnum):
    created = "created"
    running = "running"
    completed = "completed"
    stopped = "stopped"
    failed = "failed"


class Outcome(StrEnum):
    success = "success"
    failure = "failure"


class TokenKind(StrEnum):
    api = "api"
    login = "login"  # one-time, exchanged for an api token at /api/v1/auth/login


class RigRecord(Base):
    """A rig the lab has run on (its row; the devices themselves are farm_core.rig.Rig)."""

    __tablename__ = "rigs"

    id: Mapped[int] = mapped_column(primary_key=True)
    name: Mapped[str] = mapped_column(String(128), unique=True)
    kind: Mapped[str] = mapped_column(String(16))  # sim | hardware
    spec: Mapped[str] = mapped_column(String(1024))  # 'sim' or the rig file path
    created_at: Mapped[datetime] = mapped_column(default=utcnow)


class Task(Base):
    __tablename__ = "tasks"

    id: Mapped[int] = mapped_column(primary_key=True)
    name: Mapped[str] = mapped_column(String(64), unique=True)
    description: Mapped[str] = mapped_column(Text, default="")


class DemoSession(Base):
    """A demonstration session: one operator recording episodes of one task on one rig."""

    __tablename__ = "demo_sessions"

    id: Mapped[int] = mapped_column(primary_key=True)
    name: Mapped[str] = mapped_column(String(256))
    task_id: Mapped[int] = mapped_column(ForeignKey("tasks.id"), index=True)
    rig_id: Mapped[int | None] = mapped_column(ForeignKey("rigs.id"), index=True)
    operator: Mapped[str] = mapped_column(String(128), default="expert")
    notes: Mapped[str] = mapped_column(Text, default="")
    created_at: Mapped[datetime] = mapped_column(default=utcnow)
    closed_at: Mapped[datetime | None] = mapped_column(default=None)

    task: Mapped[Task] = relationship(lazy="joined")
    episodes: Mapped[list[Episode]] = relationship(back_populates="session", cascade="all, delete-orphan")


class Episode(Base):
    """One raw recorded episode (MCAP + episode.json in ``path``)."""

    __tablename__ = "episodes"
    __table_args__ = (UniqueConstraint("session_id", "index", name="session_index"),)

    id: Mapped[int] = mapped_column(primary_key=True)
    session_id: Mapped[int] = mapped_column(ForeignKey("demo_sessions.id", ondelete="CASCADE"), index=True)
    index: Mapped[int] = mapped_column(Integer)
    status: Mapped[str] = mapped_column(String(16), default=EpisodeStatus.recording, index=True)
    operator: Mapped[str] = mapped_column(String(128), default="expert")
    seed: Mapped[int | None] = mapped_column(default=None)
    success: Mapped[bool | None] = mapped_column(default=None)
    notes: Mapped[str] = mapped_column(Text, default="")
    stream_stats: Mapped[dict[str, Any]] = mapped_column(default=dict)
    path: Mapped[str | None] = mapped_column(String(1024), default=None)
    duration_s: Mapped[float | None] = mapped_column(default=None)
    started_at: Mapped[datetime] = mapped_column(default=utcnow)
    ended_at: Mapped[datetime | None] = mapped_column(default=None)
    deleted_at: Mapped[datetime | None] = mapped_column(default=None)
    trash_path: Mapped[str | None] = mapped_column(String(1024), default=None)

    session: Mapped[DemoSession] = relationship(back_populates="episodes")


dataset_episodes = Table(
    "dataset_episodes",
    Base.metadata,
    Column("dataset_id", ForeignKey("datasets.id", ondelete="CASCADE"), primary_key=True),
    Column("episode_id", ForeignKey("episodes.id", ondelete="CASCADE"), primary_key=True),
)


class Dataset(Base):
    """A training dataset of one variant built from episodes (zarr store at ``path``)."""

    __tablename__ = "datasets"

    id: Mapped[int] = mapped_column(primary_key=True)
    name: Mapped[str] = mapped_column(String(256))
    variant: Mapped[str] = mapped_column(String(32))
    task_id: Mapped[int | None] = mapped_column(ForeignKey("tasks.id"), index=True)
    status: Mapped[str] = mapped_column(String(16), default=DatasetStatus.building)
    path: Mapped[str | None] = mapped_column(String(1024), default=None)
    statistics: Mapped[dict[str, Any]] = mapped_column(default=dict)
    error: Mapped[str | None] = mapped_column(Text, default=None)
    created_at: Mapped[datetime] = mapped_column(default=utcnow)

    episodes: Mapped[list[Episode]] = relationship(secondary=dataset_episodes)
    task: Mapped[Task | None] = relationship(lazy="joined")


class Job(Base):
    """A long job run in a worker process: a training run or a dataset build (``dataset_id``: the dataset
    it trains on or builds)."""

    __tablename__ = "jobs"

    id: Mapped[int] = mapped_column(primary_key=True)
    kind: Mapped[str] = mapped_column(String(32), index=True)
    status: Mapped[str] = mapped_column(String(16), default=JobStatus.queued, index=True)
    params: Mapped[dict[str, Any]] = mapped_column(default=dict)
    command: Mapped[list[str]] = mapped_column(default=list)
    out_dir: Mapped[str | None] = mapped_column(String(1024), default=None)
    progress: Mapped[float] = mapped_column(default=0.0)
    metrics: Mapped[dict[str, Any]] = mapped_column(default=dict)
    result: Mapped[dict[str, Any]] = mapped_column(default=dict)
    log: Mapped[str] = mapped_column(Text, default="")
    pid: Mapped[int | None] = mapped_column(default=None)
    exit_code: Mapped[int | None] = mapped_column(default=None)
    error: Mapped[str | None] = mapped_column(Text, default=None)
    dataset_id: Mapped[int | None] = mapped_column(ForeignKey("datasets.id", ondelete="SET NULL"), index=True)
    created_at: Mapped[datetime] = mapped_column(default=utcnow)
    started_at: Mapped[datetime | None] = mapped_column(default=None)
    finished_at: Mapped[datetime | None] = mapped_column(default=None)

    checkpoints: Mapped[list[Checkpoint]] = relationship(back_populates="job")


class Checkpoint(Base):
    """A policy checkpoint directory (safetensors + JSON config)."""

    __tablename__ = "checkpoints"

    id: Mapped[int] = mapped_column(primary_key=True)
    job_id: Mapped[int | None] = mapped_column(ForeignKey("jobs.id", ondelete="SET NULL"), index=True)
    name: Mapped[str] = mapped_column(String(256))
    variant: Mapped[str | None] = mapped_column(String(32), default=None)
    path: Mapped[str] = mapped_column(String(1024), unique=True)
    step: Mapped[int | None] = mapped_column(default=None)
    metrics: Mapped[dict[str, Any]] = mapped_column(default=dict)
    created_at: Mapped[datetime] = mapped_column(default=utcnow)

    job: Mapped[Job | None] = relationship(back_populates="checkpoints")

    @property
    def shipped(self) -> bool:
        """A policy shipped with the package: its path is ``shipped:NAME`` (registered at server start)."""
        return self.path.startswith("shipped:")

    @property
    def task(self) -> str | None:
        """The task the checkpoint was trained for, where known (a shipped policy records it)."""
        task = (self.metrics or {}).get("task")
        return str(task) if task else None


class DeploymentRun(Base):
    """A series of rollouts of one policy on one task."""

    __tablename__ = "deployment_runs"

    id: Mapped[int] = mapped_column(primary_key=True)
    name: Mapped[str] = mapped_column(String(256))
    task: Mapped[str] = mapped_column(String(64))
    policy: Mapped[str] = mapped_column(String(32))  # checkpoint | expert | expert-binary
    checkpoint_id: Mapped[int | None] = mapped_column(ForeignKey("checkpoints.id", ondelete="SET NULL"))
    n_rollouts: Mapped[int] = mapped_column(default=20)
    seed: Mapped[int] = mapped_column(default=0)
    max_duration_s: Mapped[float | None] = mapped_column(default=None)  # simulated seconds per rollout
    status: Mapped[str] = mapped_column(String(16), default=RunStatus.created, index=True)
    error: Mapped[str | None] = mapped_column(Text, default=None)
    created_at: Mapped[datetime] = mapped_column(default=utcnow)
    started_at: Mapped[datetime | None] = mapped_column(default=None)
    finished_at: Mapped[datetime | None] = mapped_column(default=None)

    rollouts: Mapped[list[Rollout]] = relationship(
        back_populates="run", cascade="all, delete-orphan", order_by="Rollout.index"
    )
    checkpoint: Mapped[Checkpoint | None] = relationship()


class Rollout(Base):
    """One rollout: automatic outcome (simulation), optional manual label, force trace, W1 to the demos."""

    __tablename__ = "rollouts"
    __table_args__ = (UniqueConstraint("run_id", "index", name="run_index"),)

    id: Mapped[int] = mapped_column(primary_key=True)
    run_id: Mapped[int] = mapped_column(ForeignKey("deployment_runs.id", ondelete="CASCADE"), index=True)
    index: Mapped[int] = mapped_column(Integer)
    seed: Mapped[int | None] = mapped_column(default=None)
    outcome_auto: Mapped[str | None] = mapped_column(String(16), default=None)
    failure: Mapped[str | None] = mapped_column(String(32), default=None)
    outcome_manual: Mapped[str | None] = mapped_column(String(16), default=None)
    notes: Mapped[str] = mapped_column(Text, default="")
    peak_force_n: Mapped[float | None] = mapped_column(default=None)
    duration_s: Mapped[float | None] = mapped_column(default=None)
    force_trace: Mapped[list[float]] = mapped_column(default=list)  # normal force (N, FEATS sign) at 25 Hz
    w1_n: Mapped[float | None] = mapped_column(default=None)
    path: Mapped[str | None] = mapped_column(String(1024), default=None)
    created_at: Mapped[datetime] = mapped_column(default=utcnow)

    run: Mapped[DeploymentRun] = relationship(back_populates="rollouts")

    @property
    def outcome(self) -> str | None:
        """The manual label when given, else the automatic outcome."""
        return self.outcome_manual or self.outcome_auto


class ApiToken(Base):
    """A bearer token, stored only as its SHA-256 hash."""

    __tablename__ = "api_tokens"

    id: Mapped[int] = mapped_column(primary_key=True)
    name: Mapped[str] = mapped_column(String(128))
    kind: Mapped[str] = mapped_column(String(16), default=TokenKind.api)
    token_hash: Mapped[str] = mapped_column(String(64), unique=True)
    prefix: Mapped[str] = mapped_column(String(16))
    created_at: Mapped[datetime] = mapped_column(default=utcnow)
    last_used_at: Mapped[datetime | None] = mapped_column(default=None)
    expires_at: Mapped[datetime | None] = mapped_column(default=None)
    used_at: Mapped[datetime | None] = mapped_column(default=None)
    revoked_at: Mapped[datetime | None] = mapped_column(default=None)


class AuditEvent(Base):
    """Who did what: every state-changing request and runtime transition."""

    __tablename__ = "audit_events"

    id: Mapped[int] = mapped_column(primary_key=True)
    at: Mapped[datetime] = mapped_column(default=utcnow, index=True)
    actor: Mapped[str] = mapped_column(String(128), default="system")
    action: Mapped[str] = mapped_column(String(64))
    target_type: Mapped[str | None] = mapped_column(String(32), default=None)
    target_id: Mapped[int | None] = mapped_column(default=None)
    detail: Mapped[dict[str, Any]] = mapped_column(default=dict)
