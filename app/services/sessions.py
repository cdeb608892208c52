"""Tasks and demonstration sessions (``/tasks``, ``/sessions``)."""

from __future__ import annotations

from sqlalchemy import select
from sqlalchemy.orm import Session

from app.db.base import utcnow
from app.db.models import DemoSession, Episode, RigRecord, Task
from app.db.session import Database
from app.services.audit import AuditLog, add_audit
from app.services.errors import ConflictError, InvalidRequestError, NotFoundError
from app.services.rig_runtime import RigRuntime
from sim.tasks.registry import TASKS


def find_task(s: Session, name: str) -> Task:
    """The task row called ``name``; InvalidRequestError naming the known tasks when there is none."""
    task = s.scalar(select(Task).where(Task.name == name))
    if task is None:
        known = ", ".join(sorted(TASKS))
        raise InvalidRequestError(f"unknown task '{name}' (known: {known})")
    return task


class SessionService:
    """Sessions of demonstrations of one task on the lab's rig; a session recording an episode stays open."""

    def __init__(self, db: Database, runtime: RigRuntime, audit: AuditLog) -> None:
        self.db = db
        self.runtime = runtime
        self.audit = audit

    def list_tasks(self) -> list[Task]:
        with self.db.session() as s:
            return list(s.scalars(select(Task).order_by(Task.id)))

    def create_session(self, actor: str, name: str, task: str, operator: str, notes: str) -> DemoSession:
        with self.db.session() as s:
            t = find_task(s, task)
            rig = s.scalar(select(RigRecord).order_by(RigRecord.id.desc()))
            row = DemoSession(name=name, task_id=t.id, rig_id=rig.id if rig else None, operator=operator, notes=notes)
            s.add(row)
            s.flush()
            add_audit(s, actor, "session.create", "session", row.id)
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
            add_audit(s, actor, "session.close", "session", row.id)
            return row
