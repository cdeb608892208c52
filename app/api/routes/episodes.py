"""Episodes: start/save/discard/stop a recording; list, label, annotate, delete (to the trash), restore,
download the MCAP."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Query
from fastapi.responses import FileResponse

from app.api.deps import IdPath, IdQuery, LabDep, TokenDep
from app.api.errors import error_responses
from app.api.schemas import EpisodeLabel, EpisodeOut, EpisodeStart, EpisodeUpdate

router = APIRouter(prefix="/episodes", tags=["episodes"], responses=error_responses(401))

Limit = Annotated[int, Query(ge=1, le=1000)]
Offset = Annotated[int, Query(ge=0, le=10_000_000)]
StatusQ = Annotated[str | None, Query(pattern="^(recording|saved|discarded|incomplete)$")]


@router.post(
    "",
    response_model=EpisodeOut,
    status_code=201,
    summary="start recording an episode in a session (one recording at a time: 409 otherwise)",
    responses=error_responses(404, 409, 422, 503),
)
def start_episode(body: EpisodeStart, lab: LabDep, token: TokenDep) -> EpisodeOut:
    return EpisodeOut.model_validate(lab.episodes.start_episode(token.name, body.session_id, body.operator, body.seed))


def _finish(action: str, episode_id: IdPath, lab: LabDep, token: TokenDep) -> EpisodeOut:
    return EpisodeOut.model_validate(lab.episodes.finish_episode(token.name, episode_id, action))


@router.post("/{episode_id}/save", response_model=EpisodeOut, responses=error_responses(404, 409))
def save_episode(episode_id: IdPath, lab: LabDep, token: TokenDep) -> EpisodeOut:
    """Keep the episode being recorded (status saved)."""
    return _finish("save", episode_id, lab, token)


@router.post("/{episode_id}/discard", response_model=EpisodeOut, responses=error_responses(404, 409))
def discard_episode(episode_id: IdPath, lab: LabDep, token: TokenDep) -> EpisodeOut:
    """Throw the episode being recorded away (status discarded) to redo it."""
    return _finish("discard", episode_id, lab, token)


@router.post("/{episode_id}/stop", response_model=EpisodeOut, responses=error_responses(404, 409))
def stop_episode(episode_id: IdPath, lab: LabDep, token: TokenDep) -> EpisodeOut:
    """End the recording without confirming it (kept, status incomplete)."""
    return _finish("stop", episode_id, lab, token)


@router.get("", response_model=list[EpisodeOut])
def list_episodes(
    lab: LabDep,
    token: TokenDep,
    session_id: IdQuery = None,
    status: StatusQ = None,
    include_deleted: bool = False,
    limit: Limit = 100,
    offset: Offset = 0,
) -> list[EpisodeOut]:
    rows = lab.episodes.list_episodes(session_id, status, include_deleted, limit, offset)
    return [EpisodeOut.model_validate(e) for e in rows]


@router.get("/{episode_id}", response_model=EpisodeOut, responses=error_responses(404))
def get_episode(episode_id: IdPath, lab: LabDep, token: TokenDep) -> EpisodeOut:
    return EpisodeOut.model_validate(lab.episodes.get_episode(episode_id))


@router.patch("/{episode_id}", response_model=EpisodeOut, responses=error_responses(404, 409, 422))
def update_episode(episode_id: IdPath, body: EpisodeUpdate, lab: LabDep, token: TokenDep) -> EpisodeOut:
    """Set the success label and/or the notes (only the fields sent change) of a saved or incomplete episode
    that is not in the trash (409 otherwise)."""
    fields = body.model_dump(exclude_unset=True)
    return EpisodeOut.model_validate(lab.episodes.update_episode(token.name, episode_id, fields))


@router.put("/{episode_id}/label", response_model=EpisodeOut, responses=error_responses(404, 409))
def label_episode(episode_id: IdPath, body: EpisodeLabel, lab: LabDep, token: TokenDep) -> EpisodeOut:
    """Label the episode a success (true), a failure (false), or clear the label (null)."""
    return EpisodeOut.model_validate(lab.episodes.update_episode(token.name, episode_id, {"success": body.success}))


@router.delete("/{episode_id}", response_model=EpisodeOut, responses=error_responses(404, 409))
def delete_episode(episode_id: IdPath, lab: LabDep, token: TokenDep) -> EpisodeOut:
    """Move the episode's files to the trash; POST .../restore undoes it."""
    return EpisodeOut.model_validate(lab.episodes.delete_episode(token.name, episode_id))


@router.post("/{episode_id}/restore", response_model=EpisodeOut, responses=error_responses(404, 409))
def restore_episode(episode_id: IdPath, lab: LabDep, token: TokenDep) -> EpisodeOut:
    return EpisodeOut.model_validate(lab.episodes.restore_episode(token.name, episode_id))


@router.get(
    "/{episode_id}/mcap",
    response_class=FileResponse,
    summary="download the raw episode (MCAP, opens in Foxglove)",
    responses={200: {"content": {"application/octet-stream": {}}}, **error_responses(404, 409)},
)
def download_mcap(episode_id: IdPath, lab: LabDep, token: TokenDep) -> FileResponse:
    path = lab.episodes.episode_mcap(episode_id)
    return FileResponse(path, media_type="application/octet-stream", filename=f"episode-{episode_id}.mcap")
