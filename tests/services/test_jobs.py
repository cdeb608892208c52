"""Job workers with real worker processes (small Python scripts that print job events, see
:mod:`app.jobs.events`; ``test_job_events.py`` runs a real ``farm train``)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import psutil
import pytest
from sqlalchemy import select

from app.db.models import Checkpoint, Job, JobKind, JobStatus
from app.db.session import Database
from app.services.errors import ConflictError
from app.services.jobs import JOB_ENV, JobManager, register_checkpoints

TRAINER = r"""
import json, pathlib, sys, time
from app.jobs.events import EventWriter
events = EventWriter.from_env()
out = pathlib.Path(sys.argv[1]); steps = int(sys.argv[2]); pause = float(sys.argv[3])
for step in range(1, steps + 1):
    events.progress(step, steps, "train")
    events.metric(step, {"loss": 1.0 / step})
    print(json.dumps({"step": step, "total_steps": steps, "loss": 1.0 / step}), flush=True)  # log, not progress
    sys.stderr.write(f"\rtrain {step}/{steps}"); sys.stderr.flush()
    if step % 2 == 0:
        ck = out / f"checkpoint-{step:04d}"; ck.mkdir(parents=True, exist_ok=True)
        (ck / "model.safetensors").write_bytes(b"\0" * 8)
        (ck / "config.json").write_text(json.dumps({"step": step}))
        events.checkpoint(step, ck)
    time.sleep(pause)
events.result({"final_loss": 1.0 / steps, "steps": steps})
print(json.dumps({"final_loss": 1.0 / steps, "steps": steps}), flush=True)
"""


def _job(db: Database, tmp_path: Path, argv: list[str], kind: str = JobKind.train) -> int:
    with db.session() as s:
        job = Job(kind=kind, command=argv, out_dir=str(tmp_path / "out"), params={"variant": "farm"})
        s.add(job)
        s.flush()
        return job.id


def _trainer(tmp_path: Path, steps: int, pause_s: float) -> list[str]:
    return [sys.executable, "-c", TRAINER, str(tmp_path / "out"), str(steps), str(pause_s)]


def test_a_job_runs_in_a_worker_process_and_streams_progress(database: Database, tmp_path: Path) -> None:
    mgr = JobManager(database, flush_interval_s=0.05)
    mgr.finishers[JobKind.train] = register_checkpoints
    job_id = _job(database, tmp_path, _trainer(tmp_path, 6, 0.05))
    live = mgr.submit(job_id)
    seen_progress = set()
    deadline = time.monotonic() + 30
    while not live.done.is_set() and time.monotonic() < deadline:
        seen_progress.add(round(live.progress, 3))
        time.sleep(0.01)
    assert live.done.is_set()
    with database.session() as s:
        job = s.get(Job, job_id)
        assert job is not None
        assert job.status == JobStatus.succeeded, job.error
        assert job.progress == 1.0
        assert job.pid is None and job.exit_code == 0
        assert os.getpid() != live.process.pid  # type: ignore[union-attr]
        assert job.metrics["loss"] == pytest.approx(1 / 6)
        assert job.result == {"final_loss": pytest.approx(1 / 6), "steps": 6}
        assert "train 6/6" in job.log  # \r-terminated tqdm-style lines are log lines too
        assert "farm-event/" not in job.log  # events are not log lines
        cks = list(s.scalars(select(Checkpoint).where(Checkpoint.job_id == job_id).order_by(Checkpoint.step)))
        assert [c.step for c in cks] == [2, 4, 6]
        assert cks[0].metrics == {"loss": pytest.approx(1 / 2)}  # the metrics of the checkpoint's step
    assert [h["step"] for h in live.history] == [1, 2, 3, 4, 5, 6]
    assert len([p for p in seen_progress if 0 < p < 1]) >= 2, seen_progress
    raw = (tmp_path / "out" / "job.log").read_text()  # the raw output, events included
    assert raw.count('"type":"metric"') == 6 and raw.count('{"step"') == 6


def test_workers_see_the_settings_without_the_server_environment_changing(
    database: Database, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """``Settings.worker_env`` reaches the worker (``farm serve --data-dir`` included); ``os.environ`` is
    left as it was."""
    from app.config import Settings

    for name in ("FARM_DATA_DIR", "FARM_DATABASE_URL", "FARM_FEATS_DEVICE"):
        monkeypatch.delenv(name, raising=False)
    before = dict(os.environ)
    settings = Settings(data_dir=tmp_path / "data", database_url=f"sqlite:///{tmp_path}/lab.db", feats_device="CPU")
    assert settings.worker_env() == {
        "FARM_DATA_DIR": str((tmp_path / "data").resolve()),
        "FARM_DATABASE_URL": f"sqlite:///{tmp_path}/lab.db",
        "FARM_FEATS_DEVICE": "cpu",
    }
    mgr = JobManager(database, worker_env=settings.worker_env())
    code = (
        "import os; from app.jobs.events import EventWriter; "
        "EventWriter.from_env().result({k: os.environ.get(k) for k in ('FARM_DATA_DIR', 'FARM_FEATS_DEVICE')})"
    )
    live = mgr.submit(_job(database, tmp_path, [sys.executable, "-c", code]))
    assert live.done.wait(30)
    with database.session() as s:
        job = s.get(Job, live.job_id)
        assert job is not None and job.status == JobStatus.succeeded, job.error
        assert job.result == {"FARM_DATA_DIR": str((tmp_path / "data").resolve()), "FARM_FEATS_DEVICE": "cpu"}
    assert dict(os.environ) == before


def test_a_failing_worker_marks_the_job_failed_with_its_stderr(database: Database, tmp_path: Path) -> None:
    mgr = JobManager(database)
    argv = [sys.executable, "-c", "import sys; sys.stderr.write('dataset is corrupted\\n'); sys.exit(3)"]
    live = mgr.submit(_job(database, tmp_path, argv))
    assert live.done.wait(30)
    with database.session() as s:
        job = s.get(Job, live.job_id)
        assert job is not None and job.status == JobStatus.failed and job.exit_code == 3
        assert job.error is not None and "dataset is corrupted" in job.error


def test_cancel_leaves_job_checkpoints_and_database_consistent(database: Database, tmp_path: Path) -> None:
    mgr = JobManager(database, cancel_grace_s=2.0)
    mgr.finishers[JobKind.train] = register_checkpoints
    live = mgr.submit(_job(database, tmp_path, _trainer(tmp_path, 1000, 0.05)))
    deadline = time.monotonic() + 30
    while len(live.checkpoints) < 2 and time.monotonic() < deadline:
        time.sleep(0.02)
    assert len(live.checkpoints) >= 2
    pid = live.process.pid  # type: ignore[union-attr]
    t0 = time.monotonic()
    mgr.cancel(live.job_id)
    assert time.monotonic() - t0 < 5
    assert not psutil.pid_exists(pid) or psutil.Process(pid).status() == psutil.STATUS_ZOMBIE
    with database.session() as s:
        job = s.get(Job, live.job_id)
        assert job is not None and job.status == JobStatus.cancelled and job.pid is None
        rows = list(s.scalars(select(Checkpoint).where(Checkpoint.job_id == live.job_id)))
    on_disk = sorted(p.parent.resolve() for p in (tmp_path / "out").rglob("model.safetensors"))
    assert sorted(Path(c.path) for c in rows) == on_disk  # every checkpoint on disk is registered, no more
    assert len(rows) >= 2
    with pytest.raises(ConflictError):
        mgr.cancel(live.job_id)


def test_cancel_of_a_queued_job_never_starts_it(database: Database, tmp_path: Path) -> None:
    mgr = JobManager(database, max_concurrent=1, cancel_grace_s=1.0)
    first = mgr.submit(_job(database, tmp_path, _trainer(tmp_path, 1000, 0.05)))
    second = mgr.submit(_job(database, tmp_path, _trainer(tmp_path / "b", 3, 0.0)))
    mgr.cancel(second.job_id)
    with database.session() as s:
        assert s.get(Job, second.job_id).status == JobStatus.cancelled  # type: ignore[union-attr]
        assert s.get(Job, second.job_id).started_at is None  # type: ignore[union-attr]
    mgr.cancel(first.job_id)
    assert first.done.is_set()


def test_orphaned_jobs_are_failed_and_their_workers_killed_at_startup(database: Database, tmp_path: Path) -> None:
    """A server killed with -9 leaves a 'running' row and a live worker; the next start cleans both."""
    job_id = _job(database, tmp_path, ["unused"])
    env = {**os.environ, JOB_ENV: str(job_id)}
    worker = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"], env=env, start_new_session=True)
    queued_id = _job(database, tmp_path, ["unused"])
    with database.session() as s:
        job = s.get(Job, job_id)
        assert job is not None
        job.status, job.pid = JobStatus.running, worker.pid
    try:
        failed = JobManager(database).recover_orphans()
        assert sorted(failed) == sorted([job_id, queued_id])
        # killed (the worker would sleep 60 s); psutil may reap it first, so the exit code is not checked
        worker.wait(timeout=10)
        with database.session() as s:
            for jid in (job_id, queued_id):
                job = s.get(Job, jid)
                assert job is not None and job.status == JobStatus.failed and "server stopped" in (job.error or "")
    finally:
        if worker.poll() is None:
            worker.kill()


def test_an_unrelated_process_with_a_recycled_pid_is_left_alone(database: Database, tmp_path: Path) -> None:
    job_id = _job(database, tmp_path, ["unused"])
    other = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(30)"])
    with database.session() as s:
        job = s.get(Job, job_id)
        assert job is not None
        job.status, job.pid = JobStatus.running, other.pid
    try:
        JobManager(database).recover_orphans()
        assert other.poll() is None
    finally:
        other.kill()
        other.wait()


def test_job_rows_are_json_serialisable(database: Database, tmp_path: Path) -> None:
    mgr = JobManager(database)
    code = "from app.jobs.events import EventWriter; EventWriter.from_env().metric(3, {'x': 1, 'ok': True})"
    live = mgr.submit(_job(database, tmp_path, [sys.executable, "-c", code]))
    assert live.done.wait(30)
    with database.session() as s:
        job = s.get(Job, live.job_id)
        assert job is not None
        json.dumps({"metrics": job.metrics, "result": job.result})
        assert job.metrics == {"x": 1.0}


def test_json_lines_that_are_no_events_are_only_log(database: Database, tmp_path: Path) -> None:
    """The spellings the manager used to scrape (progress keys, tqdm bars, a last JSON line) mean nothing now."""
    mgr = JobManager(database)
    code = (
        "import json, sys; print(json.dumps({'progress': 0.5, 'step': 1, 'total_steps': 2, 'loss': 1.0})); "
        "sys.stderr.write(' 50%|#####     | 1/2 [00:01<00:01]\\n'); print(json.dumps({'done': True}))"
    )
    live = mgr.submit(_job(database, tmp_path, [sys.executable, "-c", code]))
    assert live.done.wait(30)
    with database.session() as s:
        job = s.get(Job, live.job_id)
        assert job is not None and job.status == JobStatus.succeeded, job.error
        assert job.metrics == {} and job.result == {} and job.progress == 1.0
        assert '"progress": 0.5' in job.log and "1/2" in job.log


def test_server_shutdown_ends_workers_and_marks_their_jobs_failed(database: Database, tmp_path: Path) -> None:
    mgr = JobManager(database, cancel_grace_s=2.0)
    live = mgr.submit(_job(database, tmp_path, _trainer(tmp_path, 1000, 0.05)))
    deadline = time.monotonic() + 30
    while live.process is None and time.monotonic() < deadline:
        time.sleep(0.01)
    mgr.shutdown()
    assert live.done.is_set()
    with database.session() as s:
        job = s.get(Job, live.job_id)
        assert job is not None and job.status == JobStatus.failed and "server stopped" in (job.error or "")
    with pytest.raises(ConflictError):
        mgr.submit(_job(database, tmp_path, ["unused"]))
