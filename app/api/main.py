"""The ``/api/v1`` router: health is public, every other router needs a bearer token."""

from __future__ import annotations

from fastapi import APIRouter

from app.api.routes import auth, checkpoints, datasets, episodes, health, jobs, live, rig, runs, sessions

API_PREFIX = "/api/v1"

api_router = APIRouter()
api_router.include_router(health.router)
for module in (auth, rig, sessions, episodes, datasets, jobs, checkpoints, runs, live):
    api_router.include_router(module.router)
