"""The audit trail: one row per action a person or the system took (who, what, on which row)."""

from __future__ import annotations

from typing import Any

from sqlalchemy.orm import Session

from app.db.models import AuditEvent
from app.db.session import Database


def add_audit(
    s: Session,
    actor: str,
    action: str,
    target_type: str | None = None,
    target_id: int | None = None,
    detail: dict[str, Any] | None = None,
) -> None:
    """Add an audit row in the open session ``s`` (committed with the change it records)."""
    s.add(AuditEvent(actor=actor, action=action, target_type=target_type, target_id=target_id, detail=detail or {}))


class AuditLog:
    """Audit rows written in a session of their own."""

    def __init__(self, db: Database) -> None:
        self.db = db

    def record(self, actor: str, action: str, target_type: str | None = None, target_id: int | None = None) -> None:
        with self.db.session() as s:
            add_audit(s, actor, action, target_type, target_id)
