"""Checkpoints: those training jobs wrote, and folders registered by hand."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Query

from app.api.deps import IdPath, IdQuery, LabDep, TokenDep
from app.api.errors import error_responses
from app.api.schemas import CheckpointIn, CheckpointOut

router = APIRouter(prefix="/checkpoints", tags=["checkpoints"], responses=error_responses(401))

Limit = Annotated[int, Query(ge=1, le=1000)]
Offset = Annotated[int, Query(ge=0, le=10_000_000)]


@router.get("", response_model=list[CheckpointOut])
def list_checkpoints(
    lab: LabDep, token: TokenDep, job_id: IdQuery = None, limit: Limit = 100, offset: Offset = 0
) -> list[CheckpointOut]:
    return [CheckpointOut.model_validate(c) for c in lab.checkpoints.list_checkpoints(job_id, limit, offset)]


@router.get("/{checkpoint_id}", response_model=CheckpointOut, responses=error_responses(404))
def get_checkpoint(checkpoint_id: IdPath, lab: LabDep, token: TokenDep) -> CheckpointOut:
    return CheckpointOut.model_validate(lab.checkpoints.get_checkpoint(checkpoint_id))


@router.post(
    "",
    response_model=CheckpointOut,
    status_code=201,
    summary="register a checkpoint folder (safetensors + JSON config) trained elsewhere",
    responses=error_responses(409, 422),
)
def register_checkpoint(body: CheckpointIn, lab: LabDep, token: TokenDep) -> CheckpointOut:
    return CheckpointOut.model_validate(
        lab.checkpoints.register_checkpoint(token.name, body.path, body.name, body.variant)
    )
