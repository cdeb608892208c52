"""Datasets: build (a worker process runs ``farm dataset build``), list, get."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Query

from app.api.deps import IdPath, LabDep, TokenDep
from app.api.errors import error_responses
from app.api.schemas import DatasetIn, DatasetOut
from app.db.models import Dataset

router = APIRouter(prefix="/datasets", tags=["datasets"], responses=error_responses(401))

Limit = Annotated[int, Query(ge=1, le=1000)]
Offset = Annotated[int, Query(ge=0, le=10_000_000)]


def dataset_out(lab: LabDep, ds: Dataset) -> DatasetOut:
    out = DatasetOut.model_validate(ds)
    out.episode_ids = [e.id for e in ds.episodes]
    out.job_id = lab.datasets.dataset_job_id(ds.id)
    return out


@router.post(
    "",
    response_model=DatasetOut,
    status_code=202,
    summary="build a dataset of one variant from saved episodes (runs as a job)",
    responses=error_responses(404, 422),
)
def build_dataset(body: DatasetIn, lab: LabDep, token: TokenDep) -> DatasetOut:
    ds = lab.datasets.build_dataset(
        token.name, body.name, body.variant, body.episode_ids, body.session_id, body.only_successful
    )
    return dataset_out(lab, ds)


@router.get("", response_model=list[DatasetOut])
def list_datasets(lab: LabDep, token: TokenDep, limit: Limit = 100, offset: Offset = 0) -> list[DatasetOut]:
    return [dataset_out(lab, lab.datasets.get_dataset(d.id)) for d in lab.datasets.list_datasets(limit, offset)]


@router.get("/{dataset_id}", response_model=DatasetOut, responses=error_responses(404))
def get_dataset(dataset_id: IdPath, lab: LabDep, token: TokenDep) -> DatasetOut:
    return dataset_out(lab, lab.datasets.get_dataset(dataset_id))
