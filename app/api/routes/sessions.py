"""Demonstration sessions and the task list."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Query
from sqlalchemy import select

from app.api.deps import IdPath, LabDep, TokenDep
from app.api.errors import error_responses
from app.api.schemas import AuditOut, SessionIn, SessionOut, TaskOut
from app.db.models import AuditEvent

router = APIRouter(tags=["sessions"], responses=error_responses(401))

Limit = Annotated[int, Query(ge=1, le=1000)]
Offset = Annotated[int, Query(ge=0, le=10_000_000)]


@router.get("/tasks", response_model=list[TaskOut], summary="the tasks a session can record")
def list_tasks(lab: LabDep, token: TokenDep) -> list[TaskOut]:
    return [TaskOut.model_validate(t) for t in lab.sessions.list_tasks()]


@router.post("/sessions", response_model=SessionOut, status_code=201, responses=error_responses(422))
def create_session(body: SessionIn, lab: LabDep, token: TokenDep) -> SessionOut:
    return SessionOut.model_validate(
        lab.sessions.create_session(token.name, body.name, body.task, body.operator, body.notes)
    )


@router.get("/sessions", response_model=list[SessionOut])
def list_sessions(lab: LabDep, token: TokenDep, limit: Limit = 100, offset: Offset = 0) -> list[SessionOut]:
    return [SessionOut.model_validate(s) for s in lab.sessions.list_sessions(limit, offset)]


@router.get("/sessions/{session_id}", response_model=SessionOut, responses=error_responses(404))
def get_session(session_id: IdPath, lab: LabDep, token: TokenDep) -> SessionOut:
    return SessionOut.model_validate(lab.sessions.get_session(session_id))


@router.post("/sessions/{session_id}/close", response_model=SessionOut, responses=error_responses(404, 409))
def close_session(session_id: IdPath, lab: LabDep, token: TokenDep) -> SessionOut:
    return SessionOut.model_validate(lab.sessions.close_session(token.name, session_id))


@router.get("/audit-events", response_model=list[AuditOut], tags=["audit"], summary="who did what, newest first")
def audit_events(lab: LabDep, token: TokenDep, limit: Limit = 100, offset: Offset = 0) -> list[AuditOut]:
    with lab.db.session() as s:
        rows = s.scalars(select(AuditEvent).order_by(AuditEvent.id.desc()).limit(limit).offset(offset))
        return [AuditOut.model_validate(r) for r in rows]
