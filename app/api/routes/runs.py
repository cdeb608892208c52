"""Deployment runs: create/start/stop, their rollouts and labels, and metrics (success rate, W1)."""

from __future__ import annotations

from dataclasses import asdict
from typing import Annotated

from fastapi import APIRouter, Query

from app.api.deps import IdPath, LabDep, TokenDep
from app.api.errors import error_responses
from app.api.schemas import OperatorStatusOut, RolloutLabel, RolloutOut, RunIn, RunMetricsOut, RunOut
from app.db.models import Rollout

router = APIRouter(tags=["deployment"], responses=error_responses(401))

Limit = Annotated[int, Query(ge=1, le=1000)]
Offset = Annotated[int, Query(ge=0, le=10_000_000)]


def rollout_out(r: Rollout) -> RolloutOut:
    return RolloutOut.model_validate(r)


@router.post("/deployment-runs", response_model=RunOut, status_code=201, responses=error_responses(404, 422))
def create_run(body: RunIn, lab: LabDep, token: TokenDep) -> RunOut:
    run = lab.runs.create_run(
        token.name,
        body.name,
        body.task,
        body.policy,
        body.checkpoint_id,
        body.n_rollouts,
        body.seed,
        body.max_duration_s,
    )
    return RunOut.model_validate(run)


@router.get("/deployment-runs", response_model=list[RunOut])
def list_runs(lab: LabDep, token: TokenDep, limit: Limit = 100, offset: Offset = 0) -> list[RunOut]:
    return [RunOut.model_validate(r) for r in lab.runs.list_runs(limit, offset)]


@router.get("/deployment-runs/{run_id}", response_model=RunOut, responses=error_responses(404))
def get_run(run_id: IdPath, lab: LabDep, token: TokenDep) -> RunOut:
    return RunOut.model_validate(lab.runs.get_run(run_id))


@router.post(
    "/deployment-runs/{run_id}/start",
    response_model=RunOut,
    summary="execute the run's rollouts on the rig (409 when the rig is busy)",
    responses=error_responses(404, 409, 503),
)
def start_run(run_id: IdPath, lab: LabDep, token: TokenDep) -> RunOut:
    return RunOut.model_validate(lab.runs.start_run(token.name, run_id))


@router.post("/deployment-runs/{run_id}/stop", response_model=RunOut, responses=error_responses(404, 409))
def stop_run(run_id: IdPath, lab: LabDep, token: TokenDep) -> RunOut:
    return RunOut.model_validate(lab.runs.stop_run(token.name, run_id))


@router.get("/deployment-runs/{run_id}/rollouts", response_model=list[RolloutOut], responses=error_responses(404))
def list_rollouts(run_id: IdPath, lab: LabDep, token: TokenDep) -> list[RolloutOut]:
    return [rollout_out(r) for r in lab.runs.list_rollouts(run_id)]


@router.get("/deployment-runs/{run_id}/metrics", response_model=RunMetricsOut, responses=error_responses(404))
def run_metrics(run_id: IdPath, lab: LabDep, token: TokenDep) -> RunMetricsOut:
    """Success rate over labelled rollouts (manual label over automatic) with its 95 % Wilson interval, W1."""
    return RunMetricsOut.model_validate(asdict(lab.runs.run_metrics(run_id)))


@router.get("/rollouts/{rollout_id}", response_model=RolloutOut, responses=error_responses(404))
def get_rollout(rollout_id: IdPath, lab: LabDep, token: TokenDep) -> RolloutOut:
    return rollout_out(lab.runs.get_rollout(rollout_id))


@router.put("/rollouts/{rollout_id}/label", response_model=RolloutOut, responses=error_responses(404))
def label_rollout(rollout_id: IdPath, body: RolloutLabel, lab: LabDep, token: TokenDep) -> RolloutOut:
    """The operator's label: success or failure (with its kind: crushed, slipped, missed, timeout, other)."""
    return rollout_out(lab.runs.label_rollout(token.name, rollout_id, body.outcome, body.notes, body.failure))


@router.get("/deployment-runs/{run_id}/operator", response_model=OperatorStatusOut, responses=error_responses(404))
def operator_status(run_id: IdPath, lab: LabDep, token: TokenDep) -> OperatorStatusOut:
    """Hardware rig: the run's phase (moving to the start pose, waiting for the scene, rolling out, saving)."""
    return OperatorStatusOut.model_validate(lab.runs.operator_status(run_id))


@router.post(
    "/deployment-runs/{run_id}/scene-ready",
    response_model=OperatorStatusOut,
    summary="hardware rig: the scene is reset, start the waiting rollout (409 when none waits)",
    responses=error_responses(404, 409),
)
def scene_ready(run_id: IdPath, lab: LabDep, token: TokenDep) -> OperatorStatusOut:
    return OperatorStatusOut.model_validate(lab.runs.scene_ready(token.name, run_id))


@router.post(
    "/deployment-runs/{run_id}/end-rollout",
    response_model=OperatorStatusOut,
    summary="hardware rig: end the running rollout; the run goes on to the next (409 when none runs)",
    responses=error_responses(404, 409),
)
def end_rollout(run_id: IdPath, lab: LabDep, token: TokenDep) -> OperatorStatusOut:
    return OperatorStatusOut.model_validate(lab.runs.end_rollout(token.name, run_id))
