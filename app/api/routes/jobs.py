"""Jobs under ``/jobs``: training jobs (and dataset builds, which ``POST /datasets`` starts) listed, read and
cancelled, and every job's progress and logs as server-sent events.

Event stream (``text/event-stream``): ``log`` (one log line), ``progress`` (JSON: status, progress in
[0, 1], latest metrics), and a final ``end`` (JSON: the job) after which the stream closes.
"""

from __future__ import annotations

import asyncio
import json
from collections.abc import AsyncIterator
from typing import Annotated, Any

from fastapi import APIRouter, Query, Request
from fastapi.concurrency import run_in_threadpool
from sse_starlette import EventSourceResponse

from app.api.deps import IdPath, LabDep, TokenDep
from app.api.errors import error_responses
from app.api.schemas import JobLog, JobOut, TrainingIn

router = APIRouter(tags=["jobs"], responses=error_responses(401))

Limit = Annotated[int, Query(ge=1, le=1000)]
Offset = Annotated[int, Query(ge=0, le=10_000_000)]
KindQ = Annotated[str | None, Query(pattern="^(train|dataset_build)$")]
SSE_DOC: dict[int | str, dict[str, Any]] = {
    200: {"description": "server-sent events", "content": {"text/event-stream": {}}}
}
POLL_S = 0.2


@router.post(
    "/jobs",
    response_model=JobOut,
    status_code=202,
    summary="train a policy on a ready dataset (a worker process runs `farm train`)",
    responses=error_responses(404, 409, 422),
)
def create_training_job(body: TrainingIn, lab: LabDep, token: TokenDep) -> JobOut:
    """Dataset builds are jobs too, started by ``POST /datasets``; this starts a training job."""
    return JobOut.model_validate(
        lab.jobs.create_training_job(token.name, body.dataset_id, body.variant, body.preset, body.steps)
    )


@router.get("/jobs", response_model=list[JobOut], summary="jobs, newest first (training and dataset builds)")
def list_jobs(lab: LabDep, token: TokenDep, kind: KindQ = None, limit: Limit = 100, offset: Offset = 0) -> list[JobOut]:
    return [JobOut.model_validate(j) for j in lab.jobs.list_jobs(kind, limit, offset)]


@router.get("/jobs/{job_id}", response_model=JobOut, responses=error_responses(404))
def get_job(job_id: IdPath, lab: LabDep, token: TokenDep) -> JobOut:
    return JobOut.model_validate(lab.jobs.get_job(job_id))


@router.post("/jobs/{job_id}/cancel", response_model=JobOut, responses=error_responses(404, 409))
def cancel_job(job_id: IdPath, lab: LabDep, token: TokenDep) -> JobOut:
    """Stop the worker (SIGTERM, then SIGKILL); checkpoints a training job wrote so far stay registered."""
    return JobOut.model_validate(lab.jobs.cancel_job(token.name, job_id))


@router.get("/jobs/{job_id}/events", responses={**SSE_DOC, **error_responses(404)})
async def job_events(job_id: IdPath, request: Request, lab: LabDep, token: TokenDep) -> EventSourceResponse:
    await run_in_threadpool(lab.jobs.get_job, job_id)
    return EventSourceResponse(job_stream(request, lab, job_id), ping=15)


@router.get("/jobs/{job_id}/log", response_model=JobLog, responses=error_responses(404))
def get_job_log(job_id: IdPath, lab: LabDep, token: TokenDep) -> JobLog:
    return job_log(lab, job_id)


def job_log(lab: LabDep, job_id: IdPath) -> JobLog:
    job = lab.jobs.get_job(job_id)
    live = lab.job_manager.live(job_id)
    lines = [s for _, s in live.lines_after(0)] if live is not None else job.log.splitlines()
    return JobLog(job_id=job_id, lines=lines)


async def job_stream(request: Request, lab: LabDep, job_id: IdPath) -> AsyncIterator[dict[str, str]]:
    """Log lines and progress while the job runs, then ``end`` with the final row."""
    last_seq, last_line = -1, 0
    while not await request.is_disconnected():
        live = lab.job_manager.live(job_id)
        if live is None:  # finished before this server started: replay the stored tail
            job = await run_in_threadpool(lab.jobs.get_job, job_id)
            for line in job.log.splitlines():
                yield {"event": "log", "data": line}
            yield {"event": "end", "data": JobOut.model_validate(job).model_dump_json()}
            return
        done = live.done.is_set()
        if live.seq != last_seq or done:
            last_seq = live.seq
            for n, line in live.lines_after(last_line):
                last_line = n
                yield {"event": "log", "data": line}
            with live.lock:
                progress = {"status": str(live.status), "progress": live.progress, "metrics": dict(live.metrics)}
            yield {"event": "progress", "data": json.dumps(progress)}
        if done:
            job = await run_in_threadpool(lab.jobs.get_job, job_id)
            yield {"event": "end", "data": JobOut.model_validate(job).model_dump_json()}
            return
        await asyncio.sleep(POLL_S)
