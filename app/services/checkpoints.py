"""Checkpoints (``/checkpoints``): those training jobs produced, those registered from elsewhere, and the
policies shipped with the package (registered at start as ``shipped:NAME``)."""

from __future__ import annotations

import logging
from pathlib import Path

from sqlalchemy import select

from app.config import Settings
from app.db.models import Checkpoint
from app.db.session import Database
from app.services.audit import add_audit
from app.services.errors import ConflictError, InvalidRequestError, NotFoundError, UnavailableError
from app.services.jobs import find_checkpoints
from farm_core.datasets.schema import check_variant
from farm_core.errors import FarmError
from farm_core.policy.shipped import is_shipped_ref, list_shipped, resolve_shipped

log = logging.getLogger(__name__)


class CheckpointService:
    """See the module docstring."""

    def __init__(self, settings: Settings, db: Database) -> None:
        self.settings = settings
        self.db = db

    def list_checkpoints(self, job_id: int | None, limit: int, offset: int) -> list[Checkpoint]:
        with self.db.session() as s:
            q = select(Checkpoint)
            if job_id is not None:
                q = q.where(Checkpoint.job_id == job_id)
            return list(s.scalars(q.order_by(Checkpoint.id.desc()).limit(limit).offset(offset)))

    def get_checkpoint(self, checkpoint_id: int) -> Checkpoint:
        with self.db.session() as s:
            c = s.get(Checkpoint, checkpoint_id)
            if c is None:
                raise NotFoundError(f"checkpoint {checkpoint_id} does not exist")
            return c

    def register_checkpoint(self, actor: str, path: str, name: str | None, variant: str | None) -> Checkpoint:
        """Register a checkpoint folder trained elsewhere (safetensors + JSON config) that lies under the data
        directory or ``checkpoint_import_dir``: a client cannot make the server read any folder it names."""
        if "\x00" in path:
            raise InvalidRequestError("checkpoint path must not contain NUL characters")
        try:
            folder = Path(path).expanduser().resolve()
            found = find_checkpoints(folder)
        except (OSError, RuntimeError) as err:  # no such user for ~name, a name too long, no permission
            raise InvalidRequestError(f"checkpoint path '{path}' cannot be read: {err}") from None
        roots = self._import_roots()
        if not any(folder.is_relative_to(root) for root in roots):
            raise InvalidRequestError(
                f"{folder} is outside the folders checkpoints are registered from ({', '.join(map(str, roots))}): "
                "copy it under the data directory or set FARM_CHECKPOINT_IMPORT_DIR"
            )
        if not found or folder not in found:
            raise InvalidRequestError(f"{folder} is not a checkpoint folder (needs *.safetensors and a JSON config)")
        if variant is not None:
            check_variant(variant)
        with self.db.session() as s:
            if s.scalar(select(Checkpoint).where(Checkpoint.path == str(folder))) is not None:
                raise ConflictError(f"checkpoint {folder} is already registered")
            c = Checkpoint(name=name or folder.name, variant=variant, path=str(folder))
            s.add(c)
            s.flush()
            add_audit(s, actor, "checkpoint.register", "checkpoint", c.id)
            return c

    def _import_roots(self) -> list[Path]:
        """The folders under which a client may name a checkpoint: the data directory and the import root."""
        roots = [self.settings.resolved_data_dir()]
        if self.settings.checkpoint_import_dir is not None:
            roots.append(self.settings.checkpoint_import_dir.expanduser().resolve())
        return roots

    def register_shipped_policies(self) -> list[Checkpoint]:
        """A checkpoint row per shipped policy (:mod:`farm_core.policy.shipped`), keyed by its ``shipped:NAME``
        path: added when missing, brought up to date when the policy changed; never duplicated."""
        try:
            shipped = list_shipped(self.settings.shipped_dir)
        except FarmError as err:
            log.warning("shipped policies not registered: %s", err)
            return []
        out: list[Checkpoint] = []
        with self.db.session() as s:
            for p in shipped:
                metrics = {
                    "shipped": True,
                    "task": p.task,
                    "size_bytes": p.size_bytes,
                    **({"training": p.training} if p.training is not None else {}),
                }
                c = s.scalar(select(Checkpoint).where(Checkpoint.path == p.ref))
                if c is None:
                    c = Checkpoint(name=p.title, variant=p.variant or None, path=p.ref, step=p.step, metrics=metrics)
                    s.add(c)
                    s.flush()
                    add_audit(s, "system", "checkpoint.register", "checkpoint", c.id, {"shipped": p.name})
                elif (c.variant, c.step, c.metrics) != (p.variant or None, p.step, metrics):
                    c.variant, c.step, c.metrics = p.variant or None, p.step, metrics
                out.append(c)
        return out

    def folder_of(self, ck: Checkpoint) -> str:
        """The folder of a checkpoint row (a shipped policy's ``shipped:NAME`` resolved in this server's
        folder of shipped policies)."""
        if not is_shipped_ref(ck.path):
            return ck.path
        try:
            return str(resolve_shipped(ck.path, self.settings.shipped_dir))
        except FarmError as err:
            raise UnavailableError(f"checkpoint {ck.id} ({ck.name}): {err}") from None
