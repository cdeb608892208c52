"""Job workers: training runs and dataset builds execute as separate worker processes.

A job is a command line (``python -m app.cli.main train ... --json`` and the like) started in its own
process group, never in the server's event loop or control loop. Its standard output and error are read
line by line (``\\r`` ends a line too, so tqdm bars count). What the job manager learns from a worker
comes only from the typed events of :mod:`app.jobs.events` on its standard output (progress, metrics,
checkpoints, an error, the result); a malformed event is logged and skipped, and every other line is log.

Progress, metrics and log lines are kept in memory for live streaming (:class:`JobLive`) and written to
the database at most every ``flush_interval_s``; the full log also goes to ``<out_dir>/job.log``.
Cancelling sends SIGTERM to the process group, then SIGKILL after a grace period; the job ends
``cancelled`` and its finisher still runs, so checkpoints written so far are registered and the database
matches the files. Jobs left queued or running by a crashed server are marked failed at start-up
(:meth:`JobManager.recover_orphans`), and a worker that outlived its server is killed.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import signal
import subprocess
import threading
import time
from collections import deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import psutil
from sqlalchemy import select
from sqlalchemy.orm import Session

from app.db.base import utcnow
from app.db.models import Checkpoint, Job, JobStatus
from app.db.session import Database
from app.jobs.events import (
    JOB_ENV,
    CheckpointEvent,
    ErrorEvent,
    Event,
    MetricEvent,
    ProgressEvent,
    ResultEvent,
    parse_event,
)
from app.services.errors import ConflictError, NotFoundError

log = logging.getLogger(__name__)

__all__ = ["JOB_ENV", "JobLive", "JobManager", "find_checkpoints", "register_checkpoints"]
LOG_TAIL_LINES = 400
LIVE_LOG_LINES = 5000
METRICS_HISTORY = 5000


@dataclass
class JobLive:
    """In-memory state of a running job for streaming; ``seq`` grows with every change."""

    job_id: int
    status: str = JobStatus.queued
    progress: float = 0.0
    #: the latest value of every metric, and the metric records (``{"step": s, **values}``) in order
    metrics: dict[str, Any] = field(default_factory=dict)
    history: deque[dict[str, Any]] = field(default_factory=lambda: deque(maxlen=METRICS_HISTORY))
    lines: deque[tuple[int, str]] = field(default_factory=lambda: deque(maxlen=LIVE_LOG_LINES))
    line_count: int = 0
    result: dict[str, Any] = field(default_factory=dict)
    checkpoints: list[CheckpointEvent] = field(default_factory=list)
    #: the worker's error event, if it sent one
    error: ErrorEvent | None = None
    #: the message of the latest progress event
    message: str | None = None
    cancel_requested: bool = False
    stopped_by_shutdown: bool = False
    process: subprocess.Popen[bytes] | None = None
    done: threading.Event = field(default_factory=threading.Event)
    seq: int = 0
    lock: threading.Lock = field(default_factory=threading.Lock)

    def add_line(self, line: str) -> None:
        with self.lock:
            self.line_count += 1
            self.lines.append((self.line_count, line))
            self.seq += 1

    def lines_after(self, n: int) -> list[tuple[int, str]]:
        with self.lock:
            return [(i, s) for i, s in self.lines if i > n]

    def apply(self, event: Event) -> None:
        """Take in one event of the worker."""
        with self.lock:
            if isinstance(event, ProgressEvent):
                self.progress = event.fraction
                self.message = event.message
            elif isinstance(event, MetricEvent):
                self.metrics.update(event.values)
                self.history.append({"step": event.step, **event.values})
            elif isinstance(event, CheckpointEvent):
                self.checkpoints.append(event)
            elif isinstance(event, ErrorEvent):
                self.error = event
            elif isinstance(event, ResultEvent):
                self.result = dict(event.data)
            self.seq += 1

    def metrics_at(self, step: int) -> dict[str, float]:
        """The metric values recorded at ``step`` (empty when none were)."""
        with self.lock:
            for rec in reversed(self.history):
                if rec.get("step") == step:
                    return {k: v for k, v in rec.items() if k != "step"}
        return {}


#: called after a job's process ended (any status) with a DB session, the job row and its live state
Finisher = Callable[[Session, Job, JobLive], object]


def find_checkpoints(out_dir: Path) -> list[Path]:
    """Checkpoint folders under ``out_dir``: those holding a ``*.safetensors`` file and a JSON config."""
    if not out_dir.is_dir():
        return []
    found: set[Path] = set()
    for weights in out_dir.rglob("*.safetensors"):
        folder = weights.parent
        if any(folder.glob("*.json")):
            found.add(folder)
    return sorted(found)


def register_checkpoints(s: Session, job: Job, live: JobLive | None) -> list[Checkpoint]:
    """Make the job's checkpoint rows match its files: add those on disk, drop rows whose files vanished."""
    paths: dict[str, CheckpointEvent | None] = {}
    if job.out_dir:
        for folder in find_checkpoints(Path(job.out_dir)):
            paths[str(folder.resolve())] = None
    for reported in live.checkpoints if live else []:
        p = Path(reported.path)
        if p.exists():
            folder = p if p.is_dir() else p.parent
            paths[str(folder.resolve())] = reported
    existing = {c.path: c for c in s.scalars(select(Checkpoint).where(Checkpoint.job_id == job.id))}
    for path, c in list(existing.items()):
        if not Path(path).exists():
            s.delete(c)
            del existing[path]
    out: list[Checkpoint] = list(existing.values())
    for path, event in paths.items():
        if path in existing:
            continue
        if s.scalar(select(Checkpoint).where(Checkpoint.path == path)) is not None:
            continue
        ck = Checkpoint(
            job_id=job.id,
            name=f"job{job.id}-{Path(path).name}",
            variant=job.params.get("variant"),
            path=path,
            step=event.step if event is not None else _step_from_config(Path(path)),
            metrics=live.metrics_at(event.step) if event is not None and live is not None else {},
        )
        s.add(ck)
        out.append(ck)
    return out


def _step_from_config(folder: Path) -> int | None:
    for cfg in folder.glob("*.json"):
        with contextlib.suppress(OSError, ValueError):
            data = json.loads(cfg.read_text())
            if isinstance(data, dict):
                for key in ("step", "global_step", "steps"):
                    if isinstance(data.get(key), int):
                        return int(data[key])
    return None


class JobManager:
    """Runs queued jobs as worker processes, at most ``max_concurrent`` at a time."""

    def __init__(
        self,
        db: Database,
        max_concurrent: int = 1,
        cancel_grace_s: float = 5.0,
        flush_interval_s: float = 0.5,
        worker_env: Mapping[str, str] | None = None,
    ) -> None:
        self.db = db
        #: variables set in every worker's environment on top of the server's (the settings it must see)
        self.worker_env = dict(worker_env or {})
        self.max_concurrent = max_concurrent
        self.cancel_grace_s = cancel_grace_s
        self.flush_interval_s = flush_interval_s
        self.finishers: dict[str, Finisher] = {}
        self._live: dict[int, JobLive] = {}
        self._queue: deque[int] = deque()
        self._running: set[int] = set()
        self._lock = threading.Lock()
        self._closed = False

    # -- start-up -----------------------------------------------------------------------------------------
    def recover_orphans(self) -> list[int]:
        """Mark jobs a crashed server left queued/running as failed; kill workers that outlived it."""
        failed: list[int] = []
        with self.db.session() as s:
            jobs = s.scalars(select(Job).where(Job.status.in_([JobStatus.queued, JobStatus.running]))).all()
            for job in jobs:
                if job.id in self._live:
                    continue
                if job.pid is not None:
                    _kill_orphan(job.pid, job.id)
                job.status = JobStatus.failed
                job.error = "the server stopped while this job was queued or running; start it again"
                job.finished_at = utcnow()
                job.pid = None
                finisher = self.finishers.get(job.kind)
                if finisher is not None:
                    try:
                        finisher(s, job, JobLive(job.id, status=JobStatus.failed))
                    except Exception:
                        log.exception("finisher of orphaned job %s failed", job.id)
                failed.append(job.id)
        return failed

    # -- submit / cancel ------------------------------------------------------------------------------------
    def submit(self, job_id: int) -> JobLive:
        """Queue the job (its row must exist with a command); it starts when a worker slot is free."""
        with self._lock:
            if self._closed:
                raise ConflictError("the server is shutting down; submit the job again after restart")
            live = JobLive(job_id)
            self._live[job_id] = live
            self._queue.append(job_id)
        self._schedule()
        return live

    def live(self, job_id: int) -> JobLive | None:
        with self._lock:
            return self._live.get(job_id)

    def cancel(self, job_id: int) -> None:
        """Cancel a queued or running job; returns once the worker process is gone."""
        with self._lock:
            live = self._live.get(job_id)
            queued = job_id in self._queue
            if queued:
                self._queue.remove(job_id)
        if live is None or live.done.is_set():
            with self.db.session() as s:
                job = s.get(Job, job_id)
                if job is None:
                    raise NotFoundError(f"job {job_id} does not exist")
                raise ConflictError(f"job {job_id} is {job.status}; only queued or running jobs can be cancelled")
        live.cancel_requested = True
        if queued:
            self._finish(live, JobStatus.cancelled, None, "cancelled before it started")
            return
        # the runner may be between dequeue and Popen: it checks cancel_requested on both sides of Popen
        deadline = time.monotonic() + self.cancel_grace_s
        while live.process is None and not live.done.is_set() and time.monotonic() < deadline:
            time.sleep(0.01)
        proc = live.process
        if proc is not None:
            _terminate_group(proc, self.cancel_grace_s)
        live.done.wait(timeout=self.cancel_grace_s + 10.0)

    def shutdown(self) -> None:
        """Stop accepting jobs and end running ones (they are marked failed so that a restart is clear)."""
        with self._lock:
            self._closed = True
            queued = list(self._queue)
            self._queue.clear()
            running = [self._live[j] for j in self._running]
        for job_id in queued:
            self._finish(self._live[job_id], JobStatus.failed, None, "the server stopped before the job started")
        for live in running:
            live.stopped_by_shutdown = True
            live.cancel_requested = True
            if live.process is not None:
                _terminate_group(live.process, self.cancel_grace_s)
        for live in running:
            live.done.wait(timeout=self.cancel_grace_s + 10.0)

    # -- running ------------------------------------------------------------------------------------------
    def _schedule(self) -> None:
        while True:
            with self._lock:
                if self._closed or not self._queue or len(self._running) >= self.max_concurrent:
                    return
                job_id = self._queue.popleft()
                self._running.add(job_id)
                live = self._live[job_id]
            threading.Thread(target=self._run, args=(live,), name=f"farm-job-{job_id}", daemon=True).start()

    def _run(self, live: JobLive) -> None:
        launch = self._launch_of(live)
        if launch is None:
            return
        argv, out_dir, cwd = launch
        if out_dir is not None:
            out_dir.mkdir(parents=True, exist_ok=True)
        log_file: IO[str] | None = (out_dir / "job.log").open("a", encoding="utf-8") if out_dir else None
        proc = self._start_worker(live, argv, cwd, log_file)
        if proc is None:
            return
        stderr_tail = self._follow(live, proc, log_file)
        status, message = _outcome(live, proc.returncode, stderr_tail)
        self._finish(live, status, proc.returncode, message)

    def _launch_of(self, live: JobLive) -> tuple[list[str], Path | None, str | None] | None:
        """The job's command line, output folder and working directory from its row; None (the job
        finished as failed or cancelled) when the row is gone or the job was cancelled before it started."""
        with self.db.session() as s:
            job = s.get(Job, live.job_id)
            if job is None:
                self._finish(live, JobStatus.failed, None, "job row vanished")
                return None
            argv = list(job.command)
            out_dir = Path(job.out_dir) if job.out_dir else None
            cwd = job.params.get("cwd")
        if live.cancel_requested:
            self._finish(live, JobStatus.cancelled, None, "cancelled before it started")
            return None
        return argv, out_dir, cwd

    def _start_worker(
        self, live: JobLive, argv: list[str], cwd: str | None, log_file: IO[str] | None
    ) -> subprocess.Popen[bytes] | None:
        """Start the worker process in its own session and mark the job running (terminating it at once
        when it was cancelled meanwhile); None, with the job finished as failed, when it cannot start."""
        env = {**os.environ, **self.worker_env}
        env[JOB_ENV] = str(live.job_id)
        env["PYTHONUNBUFFERED"] = "1"
        try:
            proc = subprocess.Popen(
                argv,
                stdout=subprocess.PIPE,
                stderr=subprocess.PIPE,
                stdin=subprocess.DEVNULL,
                cwd=cwd,
                env=env,
                start_new_session=True,
            )
        except OSError as err:
            if log_file:
                log_file.close()
            self._finish(live, JobStatus.failed, None, f"cannot start the worker: {err}")
            return None
        live.process = proc
        live.status = JobStatus.running
        if live.cancel_requested:  # cancelled while starting
            _terminate_group(proc, self.cancel_grace_s)
        with self.db.session() as s:
            job = s.get(Job, live.job_id)
            assert job is not None
            job.status = JobStatus.running
            job.pid = proc.pid
            job.started_at = utcnow()
        return proc

    def _follow(self, live: JobLive, proc: subprocess.Popen[bytes], log_file: IO[str] | None) -> deque[str]:
        """Read the worker's output until it exits: every line into ``log_file``, its events applied to
        ``live``, the other lines kept as its log, the state flushed to the database as it changes; closes
        ``log_file`` and returns the last lines of standard error."""
        stderr_tail: deque[str] = deque(maxlen=20)

        def on_line(stream: str, line: str) -> None:
            if log_file is not None:
                log_file.write(line + "\n")  # the raw output, events included
            event = parse_event(line) if stream == "stdout" else None
            if event is not None:
                live.apply(event)
                return
            live.add_line(line)
            if stream == "stderr":
                stderr_tail.append(line)

        readers = [
            threading.Thread(target=_read_lines, args=(proc.stdout, "stdout", on_line), daemon=True),
            threading.Thread(target=_read_lines, args=(proc.stderr, "stderr", on_line), daemon=True),
        ]
        for r in readers:
            r.start()
        flushed = -1
        while proc.poll() is None:
            time.sleep(0.05)
            if live.seq != flushed and self._flush_due(live):
                flushed = live.seq
                self._flush(live)
        for r in readers:
            r.join(timeout=5.0)
        if log_file is not None:
            log_file.close()
        return stderr_tail

    _last_flush: dict[int, float] = {}  # noqa: RUF012 - per-process throttle table

    def _flush_due(self, live: JobLive) -> bool:
        now = time.monotonic()
        if now - self._last_flush.get(live.job_id, 0.0) >= self.flush_interval_s:
            self._last_flush[live.job_id] = now
            return True
        return False

    def _flush(self, live: JobLive) -> None:
        try:
            with self.db.session() as s:
                job = s.get(Job, live.job_id)
                if job is None:
                    return
                with live.lock:
                    job.progress = live.progress
                    job.metrics = dict(live.metrics)
                    job.log = "\n".join(line for _, line in list(live.lines)[-LOG_TAIL_LINES:])
        except Exception:
            log.exception("flushing job %s failed", live.job_id)

    def _finish(self, live: JobLive, status: str, rc: int | None, error: str | None) -> None:
        live.status = status
        if status == JobStatus.succeeded:
            live.progress = 1.0
        try:
            with self.db.session() as s:
                job = s.get(Job, live.job_id)
                if job is None:
                    return
                with live.lock:
                    job.progress = live.progress
                    job.metrics = dict(live.metrics)
                    job.log = "\n".join(line for _, line in list(live.lines)[-LOG_TAIL_LINES:])
                    job.result = dict(live.result)
                job.status = status
                job.exit_code = rc
                job.error = error
                job.pid = None
                job.finished_at = utcnow()
                kind = job.kind
            finisher = self.finishers.get(kind)
            if finisher is not None:
                try:
                    with self.db.session() as s:
                        job = s.get(Job, live.job_id)
                        assert job is not None
                        finisher(s, job, live)
                except Exception as err:
                    log.exception("finisher of job %s failed", live.job_id)
                    with self.db.session() as s:
                        job = s.get(Job, live.job_id)
                        if job is not None and job.status == JobStatus.succeeded:
                            job.status = JobStatus.failed
                            job.error = f"the job ran but its results could not be registered: {err}"
                            live.status = job.status
        except Exception:
            log.exception("finishing job %s failed", live.job_id)
        finally:
            with live.lock:
                live.seq += 1
            live.done.set()
            with self._lock:
                self._running.discard(live.job_id)
            self._schedule()


def _outcome(live: JobLive, rc: int | None, stderr_tail: deque[str]) -> tuple[str, str | None]:
    """The status and message a worker that exited with ``rc`` ends its job with: failed when the server
    stopped, cancelled when asked, succeeded on 0, else failed with its error event or, without one (a
    crash, a signal), the end of its standard error."""
    if live.stopped_by_shutdown:
        return JobStatus.failed, "the server stopped while the job ran; start it again"
    if live.cancel_requested:
        return JobStatus.cancelled, "cancelled"
    if rc == 0:
        return JobStatus.succeeded, None
    if live.error is not None:
        return JobStatus.failed, f"worker exited with code {rc}: {live.error.message}"
    last = " | ".join(list(stderr_tail)[-3:])
    return JobStatus.failed, f"worker exited with code {rc}" + (f": {last}" if last else "")


def _read_lines(stream: IO[bytes] | None, name: str, on_line: Callable[[str, str], None]) -> None:
    """Call ``on_line`` for each line of ``stream``; ``\\n``, ``\\r\\n`` and a bare ``\\r`` end a line."""
    if stream is None:
        return
    buf = b""
    fd = stream.fileno()
    while True:
        try:
            chunk = os.read(fd, 65536)
        except OSError:
            break
        if not chunk:
            break
        buf += chunk.replace(b"\r\n", b"\n").replace(b"\r", b"\n")
        *lines, buf = buf.split(b"\n")
        for raw in lines:
            if raw.strip():
                on_line(name, raw.decode("utf-8", errors="replace"))
    if buf.strip():
        on_line(name, buf.decode("utf-8", errors="replace"))
    with contextlib.suppress(OSError):
        stream.close()


def _terminate_group(proc: subprocess.Popen[bytes], grace_s: float) -> None:
    """SIGTERM the worker's process group, SIGKILL it after ``grace_s``."""
    if proc.poll() is not None:
        return
    with contextlib.suppress(ProcessLookupError, PermissionError):
        os.killpg(proc.pid, signal.SIGTERM)
    try:
        proc.wait(timeout=grace_s)
    except subprocess.TimeoutExpired:
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(proc.pid, signal.SIGKILL)
        with contextlib.suppress(subprocess.TimeoutExpired):
            proc.wait(timeout=5.0)


def _kill_orphan(pid: int, job_id: int) -> None:
    """Kill ``pid`` (and its group) if it is still the worker of ``job_id``."""
    try:
        proc = psutil.Process(pid)
        if proc.environ().get(JOB_ENV) != str(job_id):
            return
    except (psutil.Error, OSError):
        return
    with contextlib.suppress(ProcessLookupError, PermissionError):
        os.killpg(pid, signal.SIGKILL)
    with contextlib.suppress(psutil.Error):
        proc.wait(timeout=5.0)
