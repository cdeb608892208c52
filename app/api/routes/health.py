"""``GET /api/v1/health``: the only endpoint that needs no token."""

from __future__ import annotations

import importlib.metadata

from fastapi import APIRouter
from sqlalchemy import text

from app.api.deps import LabDep
from app.api.schemas import Health

try:
    VERSION = importlib.metadata.version("farm-lab")
except importlib.metadata.PackageNotFoundError:
    VERSION = "0.0.0"

router = APIRouter(tags=["health"])


@router.get("/health", response_model=Health, summary="liveness and database check (no token needed)")
def health(lab: LabDep) -> Health:
    try:
        with lab.db.engine.connect() as conn:
            conn.execute(text("SELECT 1"))
        db = "ok"
    except Exception as err:
        db = f"error: {type(err).__name__}"
    return Health(version=VERSION, rig_state=str(lab.runtime.state), database=db)
