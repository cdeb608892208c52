"""``GET /api/v1/live``: where the viser live view of this server is, for the dashboard to embed."""

from __future__ import annotations

from fastapi import APIRouter, Request
from pydantic import BaseModel, Field

from app.api.deps import TokenDep

router = APIRouter(tags=["live"])


class LiveViewOut(BaseModel):
    running: bool = Field(description="the live view started with the server")
    port: int | None = Field(description="the viser port (same host as the API)")


@router.get("/live", response_model=LiveViewOut, summary="the viser live view's port, null when it is not running")
def live_view(request: Request, token: TokenDep) -> LiveViewOut:
    handle = getattr(request.app.state, "live_view", None)
    port = getattr(handle, "port", None)
    return LiveViewOut(running=handle is not None, port=int(port) if port is not None else None)
