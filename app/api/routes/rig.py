"""The rig: status, emergency stop (always accepted), reset, and a stream of runtime events."""

from __future__ import annotations

import asyncio
import json
from collections.abc import AsyncIterator
from dataclasses import asdict

from fastapi import APIRouter, BackgroundTasks, Request
from sse_starlette import EventSourceResponse

from app.api.deps import LabDep, TokenDep, UrgentTokenDep
from app.api.errors import error_responses
from app.api.schemas import EstopIn, EstopOut, RigStatus
from app.services.rig_runtime import RuntimeEvent

router = APIRouter(prefix="/rig", tags=["rig"], responses=error_responses(401))


def _status(lab: LabDep) -> RigStatus:
    snap = asdict(lab.runtime.snapshot())
    snap["state"] = str(snap["state"])
    return RigStatus.model_validate(snap)


@router.get("", response_model=RigStatus, summary="state of the rig and the current activity")
async def rig_status(lab: LabDep, token: TokenDep) -> RigStatus:
    return _status(lab)


@router.post("/estop", response_model=EstopOut, summary="emergency stop: torque off, arm stopped, activity ended")
async def estop(
    lab: LabDep, token: UrgentTokenDep, background: BackgroundTasks, body: EstopIn | None = None
) -> EstopOut:
    # runs on the event loop on purpose: it never waits for the thread pool or a command lock
    took_s = lab.runtime.estop((body.reason if body else "emergency stop") + f" (by {token.name})")
    background.add_task(lab.audit.record, token.name, "rig.estop")
    return EstopOut(state=str(lab.runtime.state), took_ms=took_s * 1e3)


@router.post(
    "/reset",
    response_model=RigStatus,
    summary="leave the e-stop, or reconnect an unavailable rig",
    responses=error_responses(409, 503),
)
def reset(lab: LabDep, token: TokenDep) -> RigStatus:
    lab.runtime.reset()
    lab.audit.record(token.name, "rig.reset")
    return _status(lab)


@router.get("/events", summary="server-sent events: state changes, episodes, rollouts, e-stops")
async def rig_events(request: Request, lab: LabDep, token: TokenDep) -> EventSourceResponse:
    loop = asyncio.get_running_loop()
    queue: asyncio.Queue[RuntimeEvent] = asyncio.Queue(maxsize=1000)

    def push(event: RuntimeEvent) -> None:
        def put() -> None:
            if not queue.full():
                queue.put_nowait(event)

        loop.call_soon_threadsafe(put)

    async def stream() -> AsyncIterator[dict[str, str]]:
        unsubscribe = lab.runtime.subscribe(push)
        try:
            yield {"event": "status", "data": _status(lab).model_dump_json()}
            while not await request.is_disconnected():
                try:
                    event = await asyncio.wait_for(queue.get(), timeout=1.0)
                except TimeoutError:
                    continue
                yield {"event": event.kind, "data": json.dumps(event.data, default=str)}
        finally:
            unsubscribe()

    return EventSourceResponse(stream(), ping=15)
