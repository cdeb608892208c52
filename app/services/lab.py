"""The lab: the services of the API's resources, composed around one database, one rig runtime and one job
manager.

Each resource has its service, as the routes have their module: :class:`~app.services.sessions.SessionService`
(tasks and sessions), :class:`~app.services.episodes.EpisodeService`,
:class:`~app.services.datasets.DatasetService`, :class:`~app.services.job_service.JobService`,
:class:`~app.services.checkpoints.CheckpointService` and :class:`~app.services.runs.RunService`. Their methods
open their own database sessions and return detached rows (their column attributes stay loaded). The
runtime's callbacks (episode ended, rollout finished) and the job finishers write the database from their
own threads. The rig itself is :attr:`Lab.runtime` (:class:`~app.services.rig_runtime.RigRuntime`).
"""

from __future__ import annotations

import sys
import threading
from pathlib import Path

from sqlalchemy import select

from app.config import Settings
from app.db.models import RigRecord, Task
from app.db.session import Database
from app.services.audit import AuditLog, add_audit
from app.services.checkpoints import CheckpointService
from app.services.datasets import DatasetService
from app.services.default_adapters import preload_sensor_estimator, preload_server_stack
from app.services.episodes import EpisodeService
from app.services.job_service import JobService
from app.services.jobs import JobManager
from app.services.rig_runtime import RigRuntime
from app.services.runs import RunService
from app.services.sessions import SessionService
from farm_core.rig.emulated import EmulatedHardware
from sim.tasks.registry import TASKS


class Lab:
    """See the module docstring."""

    def __init__(
        self,
        settings: Settings,
        db: Database,
        runtime: RigRuntime,
        job_manager: JobManager,
        python: str | None = None,
        emulators: EmulatedHardware | None = None,
    ) -> None:
        self.settings = settings
        #: the running emulators of an emulated rig (None for the simulated or a real rig); stopped at shutdown
        self.emulators = emulators
        self.db = db
        self.runtime = runtime
        self.job_manager = job_manager
        self.data_dir = settings.resolved_data_dir()
        python = python or sys.executable
        self.audit = AuditLog(db)
        trash_lock = threading.Lock()
        self.sessions = SessionService(db, runtime, self.audit)
        self.episodes = EpisodeService(settings, db, runtime, self.audit, trash_lock)
        self.datasets = DatasetService(db, job_manager, self.data_dir, python, trash_lock)
        self.jobs = JobService(db, job_manager, self.audit, self.data_dir, python)
        self.checkpoints = CheckpointService(settings, db)
        self.runs = RunService(db, runtime, self.audit, self.checkpoints, self.data_dir)

    def startup(self) -> None:
        """Seed tasks, repair what a crash left behind, then connect the rig."""
        with self.db.session() as s:
            for task_name, entry in TASKS.items():
                if s.scalar(select(Task).where(Task.name == task_name)) is None:
                    s.add(Task(name=task_name, description=entry.description))
            name = "sim" if self.settings.rig == "sim" else Path(self.settings.rig).stem
            if s.scalar(select(RigRecord).where(RigRecord.name == name)) is None:
                kind = "sim" if self.settings.rig == "sim" else "hardware"
                s.add(RigRecord(name=name, kind=kind, spec=self.settings.rig))
        self.recover_after_crash()
        self.checkpoints.register_shipped_policies()
        if self.settings.preload_policy_stack:
            preload_server_stack()
        if self.settings.connect_rig:
            self.runtime.start()
            if self.settings.preload_policy_stack and self.runtime.rig is not None:
                preload_sensor_estimator(self.runtime.rig.tactile)

    def recover_after_crash(self) -> dict[str, list[int]]:
        """Episodes still 'recording' become 'incomplete', running runs fail, orphaned jobs fail."""
        with self.db.session() as s:
            out = {"episodes": self.episodes.mark_interrupted(s), "runs": self.runs.fail_interrupted(s), "jobs": []}
            if out["episodes"] or out["runs"]:
                add_audit(s, "system", "recover", detail=out)
        out["jobs"] = self.job_manager.recover_orphans()
        return out

    def shutdown(self) -> None:
        self.job_manager.shutdown()
        self.runtime.close()
        self.stop_emulators()

    def stop_emulators(self) -> None:
        """Stop the emulated rig's emulators, after the rig's drivers let go of them (idempotent)."""
        if self.emulators is not None:
            self.emulators.stop()
