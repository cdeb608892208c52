"""Episodes (``/episodes``): recording through the rig runtime, labels, the trash, the MCAP download.

Files live under the data directory::

    episodes/session-<S>/episode-<E>/     raw episode (MCAP + episode.json), written by the recorder
    trash/episode-<E>-<time>/             deleted episodes (restorable)
"""

from __future__ import annotations

import logging
import shutil
import threading
from pathlib import Path
from typing import Any

from sqlalchemy import func, select
from sqlalchemy.orm import Session

from app.config import Settings
from app.db.base import utcnow
from app.db.models import Dataset, DatasetStatus, DemoSession, Episode, EpisodeStatus
from app.db.session import Database
from app.services.activities import RecordingRequest
from app.services.audit import AuditLog, add_audit
from app.services.default_adapters import repair_interrupted_episode
from app.services.errors import ConflictError, InvalidRequestError, NotFoundError
from app.services.rig_runtime import EpisodeEnd, RigRuntime

log = logging.getLogger(__name__)


class EpisodeService:
    """See the module docstring. ``trash_lock`` is shared with the dataset builds: taken by a delete and by
    a build's selection, so that a delete sees every dataset being built from the episode and a build never
    selects an episode being moved to the trash."""

    def __init__(
        self, settings: Settings, db: Database, runtime: RigRuntime, audit: AuditLog, trash_lock: threading.Lock
    ) -> None:
        self.settings = settings
        self.db = db
        self.runtime = runtime
        self.audit = audit
        self.data_dir = settings.resolved_data_dir()
        self._episode_lock = threading.Lock()
        self._trash_lock = trash_lock

    def mark_interrupted(self, s: Session) -> list[int]:
        """Episodes still 'recording' (the server stopped meanwhile) become 'incomplete', their files
        repaired where possible; returns their ids."""
        out: list[int] = []
        for ep in s.scalars(select(Episode).where(Episode.status == EpisodeStatus.recording)):
            if ep.path:
                try:
                    files = repair_interrupted_episode(Path(ep.path))
                except Exception as err:
                    log.warning("could not repair interrupted episode %s: %s", ep.id, err)
                    files = None
                if files is not None:
                    ep.stream_stats = files.stream_stats
                    ep.duration_s = files.duration_s
            ep.status = EpisodeStatus.incomplete
            ep.ended_at = ep.ended_at or utcnow()
            ep.notes = (ep.notes + "\n" if ep.notes else "") + "interrupted: the server stopped while recording"
            out.append(ep.id)
        return out

    def start_episode(self, actor: str, session_id: int, operator: str | None, seed: int | None) -> Episode:
        """Create the episode row and start recording; a concurrent or conflicting start raises 409."""
        if not self._episode_lock.acquire(blocking=False):
            raise ConflictError("another recording is being started; only one can run at a time")
        try:
            self.runtime.require_idle()  # fail fast with the precise message, before any row is written
            with self.db.session() as s:
                sess = s.get(DemoSession, session_id)
                if sess is None:
                    raise NotFoundError(f"session {session_id} does not exist")
                if sess.closed_at is not None:
                    raise ConflictError(f"session {session_id} is closed; create a new session to record")
                index = (s.scalar(select(func.max(Episode.index)).where(Episode.session_id == session_id)) or 0) + 1
                op = operator or sess.operator
                ep = Episode(session_id=session_id, index=index, operator=op, seed=seed)
                s.add(ep)
                s.flush()
                ep.path = str(self.data_dir / "episodes" / f"session-{session_id}" / f"episode-{ep.id}")
                task_name = sess.task.name
            request = RecordingRequest(
                episode_id=ep.id,
                episode_dir=Path(ep.path),
                task=task_name,
                operator=op,
                seed=seed,
                metadata={"session_id": session_id, "episode_index": index, "rig": self.settings.rig},
            )
            try:
                self.runtime.start_recording(request, self._on_episode_end)
            except BaseException:
                with self.db.session() as s:
                    row = s.get(Episode, ep.id)
                    if row is not None:
                        s.delete(row)
                raise
            # audited once it runs: a start that failed leaves no row an id reused later would inherit
            self.audit.record(actor, "episode.start", "episode", ep.id)
            return ep
        finally:
            self._episode_lock.release()

    def _on_episode_end(self, end: EpisodeEnd) -> None:
        with self.db.session() as s:
            ep = s.get(Episode, end.episode_id)
            if ep is None:
                return
            ep.status = end.status
            ep.ended_at = utcnow()
            ep.stream_stats = dict(end.files.stream_stats)
            ep.duration_s = end.files.duration_s
            if end.files.path:
                ep.path = end.files.path
            if end.files.incomplete and end.status == EpisodeStatus.saved:
                ep.status = EpisodeStatus.incomplete
            add_audit(s, "runtime", f"episode.{end.status}", "episode", ep.id)

    def finish_episode(self, actor: str, episode_id: int, action: str) -> Episode:
        """``save`` / ``discard`` / ``stop`` the episode being recorded."""
        snap = self.runtime.snapshot()
        if snap.episode_id != episode_id:
            self.get_episode(episode_id)  # 404 when it does not exist
            raise ConflictError(f"episode {episode_id} is not being recorded (current: {snap.episode_id})")
        self.runtime.finish_recording(action)
        self.audit.record(actor, f"episode.{action}", "episode", episode_id)
        return self.get_episode(episode_id)

    def list_episodes(
        self,
        session_id: int | None,
        status: str | None,
        include_deleted: bool,
        limit: int,
        offset: int,
    ) -> list[Episode]:
        with self.db.session() as s:
            q = select(Episode)
            if session_id is not None:
                q = q.where(Episode.session_id == session_id)
            if status is not None:
                q = q.where(Episode.status == status)
            if not include_deleted:
                q = q.where(Episode.deleted_at.is_(None))
            return list(s.scalars(q.order_by(Episode.id).limit(limit).offset(offset)))

    def get_episode(self, episode_id: int) -> Episode:
        with self.db.session() as s:
            ep = s.get(Episode, episode_id)
            if ep is None:
                raise NotFoundError(f"episode {episode_id} does not exist")
            return ep

    def update_episode(self, actor: str, episode_id: int, fields: dict[str, Any]) -> Episode:
        """Set ``success`` (True/False/None) and/or ``notes``."""
        with self.db.session() as s:
            ep = s.get(Episode, episode_id)
            if ep is None:
                raise NotFoundError(f"episode {episode_id} does not exist")
            if ep.deleted_at is not None:
                raise ConflictError(f"episode {episode_id} is in the trash; restore it to label it")
            if ep.status not in (EpisodeStatus.saved, EpisodeStatus.incomplete):
                raise ConflictError(f"episode {episode_id} is {ep.status}; only saved episodes are labelled")
            if "notes" in fields and fields["notes"] is None:
                raise InvalidRequestError("notes must be text (an empty string clears them), not null")
            if "success" in fields:
                ep.success = fields["success"]
            if "notes" in fields:
                ep.notes = fields["notes"]
            add_audit(s, actor, "episode.update", "episode", ep.id, {k: v for k, v in fields.items()})
            return ep

    def delete_episode(self, actor: str, episode_id: int) -> Episode:
        """Move the episode's files to the trash and hide it; :meth:`restore_episode` undoes it. If the
        database does not take the change, the files go back where the row says they are."""
        moved: tuple[str, Path] | None = None
        try:
            with self._trash_lock, self.db.session() as s:
                ep = s.get(Episode, episode_id)
                if ep is None:
                    raise NotFoundError(f"episode {episode_id} does not exist")
                if ep.status == EpisodeStatus.recording:
                    raise ConflictError(f"episode {episode_id} is being recorded; save, discard or stop it first")
                if ep.deleted_at is not None:
                    raise ConflictError(f"episode {episode_id} is already in the trash; restore it to undo")
                building = s.scalars(
                    select(Dataset.id).where(
                        Dataset.status == DatasetStatus.building, Dataset.episodes.any(Episode.id == ep.id)
                    )
                ).all()
                if building:
                    raise ConflictError(
                        f"episode {episode_id} is being built into dataset(s) {sorted(building)}; delete it "
                        "once the build has finished"
                    )
                if ep.path and Path(ep.path).exists():
                    trash = self.data_dir / "trash" / f"episode-{ep.id}-{utcnow().strftime('%Y%m%dT%H%M%S%f')}"
                    trash.parent.mkdir(parents=True, exist_ok=True)
                    shutil.move(ep.path, trash)
                    moved = (ep.path, trash)
                    ep.trash_path = str(trash)
                ep.deleted_at = utcnow()
                add_audit(s, actor, "episode.delete", "episode", ep.id, {"trash": ep.trash_path})
                return ep
        except BaseException:
            if moved is not None:  # the commit failed: the row still points at the episode's own folder
                shutil.move(str(moved[1]), moved[0])
            raise

    def restore_episode(self, actor: str, episode_id: int) -> Episode:
        """Undo :meth:`delete_episode`: the files back from the trash, the episode listed again (if the
        database does not take the change, the files go back to the trash the row names)."""
        moved: tuple[str, str] | None = None
        try:
            with self.db.session() as s:
                ep = s.get(Episode, episode_id)
                if ep is None:
                    raise NotFoundError(f"episode {episode_id} does not exist")
                if ep.deleted_at is None:
                    raise ConflictError(f"episode {episode_id} is not in the trash")
                if ep.trash_path and ep.path:
                    if Path(ep.path).exists():
                        raise ConflictError(f"cannot restore episode {episode_id}: {ep.path} exists again")
                    if not Path(ep.trash_path).exists():
                        raise ConflictError(
                            f"cannot restore episode {episode_id}: its files are no longer in the trash "
                            f"({ep.trash_path})"
                        )
                    Path(ep.path).parent.mkdir(parents=True, exist_ok=True)
                    shutil.move(ep.trash_path, ep.path)
                    moved = (ep.trash_path, ep.path)
                ep.trash_path = None
                ep.deleted_at = None
                add_audit(s, actor, "episode.restore", "episode", ep.id)
                return ep
        except BaseException:
            if moved is not None:
                shutil.move(moved[1], moved[0])
            raise

    def episode_mcap(self, episode_id: int) -> Path:
        ep = self.get_episode(episode_id)
        if ep.deleted_at is not None:
            raise ConflictError(f"episode {episode_id} is in the trash; restore it to download")
        if not ep.path:
            raise NotFoundError(f"episode {episode_id} has no files (status {ep.status})")
        path = Path(ep.path)
        files = sorted(path.glob("*.mcap")) if path.is_dir() else ([path] if path.suffix == ".mcap" else [])
        if not files or not files[0].is_file():
            raise NotFoundError(f"episode {episode_id} has no MCAP file under {path}")
        return files[0]
