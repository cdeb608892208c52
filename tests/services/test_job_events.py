"""The job worker protocol (:mod:`app.jobs.events`): events round-trip, strict validation, and real
``farm`` workers reporting to the job manager through it."""

from __future__ import annotations

import io
import json
import logging
import sys
from pathlib import Path

import pytest
from pydantic import ValidationError
from sqlalchemy import select

from app.db.models import Checkpoint, Job, JobKind, JobStatus
from app.db.session import Database
from app.jobs.events import (
    JOB_ENV,
    PREFIX,
    CheckpointEvent,
    ErrorEvent,
    EventWriter,
    MetricEvent,
    ProgressEvent,
    ResultEvent,
    format_event,
    parse_event,
)
from app.services.jobs import JobManager, register_checkpoints
from farm_core.policy.data import write_synthetic_dataset

EVENTS = [
    ProgressEvent.of(3, 12, "train"),
    ProgressEvent(fraction=1.0),
    MetricEvent(step=3, values={"loss": 0.25, "lr": 1e-4}),
    CheckpointEvent(step=3, path="/data/jobs/1/checkpoints/step-0000003"),
    ErrorEvent(kind="ConfigurationError", message="--steps must be >= 1"),
    ResultEvent(data={"step": 3, "checkpoint": None, "nested": {"a": [1, 2]}}),
]


@pytest.mark.parametrize("event", EVENTS, ids=lambda e: e.type)
def test_events_round_trip(event: object) -> None:
    line = format_event(event)  # type: ignore[arg-type]
    assert line.startswith(PREFIX) and "\n" not in line
    assert parse_event(line) == event
    assert parse_event("  " + line + "\r\n") == event


def test_the_writer_writes_only_in_a_job() -> None:
    out = io.StringIO()
    EventWriter(out, enabled=False).progress(1, 2)
    assert out.getvalue() == ""
    assert not EventWriter.from_env({}).enabled and EventWriter.from_env({JOB_ENV: "7"}).enabled
    w = EventWriter(out)
    w.progress(1, 4, "a")
    w.metric(1, {"loss": 2, "ema_decay": None, "flag": True, "bad": float("nan"), "note": "x"})
    w.checkpoint(1, Path("/ck"))
    w.error(ValueError("boom"))
    w.result({"ok": True})
    assert [parse_event(line) for line in out.getvalue().splitlines()] == [
        ProgressEvent(fraction=0.25, step=1, total=4, message="a"),
        MetricEvent(step=1, values={"loss": 2.0}),  # only the finite numbers
        CheckpointEvent(step=1, path="/ck"),
        ErrorEvent(kind="ValueError", message="boom"),
        ResultEvent(data={"ok": True}),
    ]


def test_the_models_refuse_what_is_out_of_range() -> None:
    with pytest.raises(ValidationError):
        ProgressEvent(fraction=1.2)
    with pytest.raises(ValidationError):
        ProgressEvent(fraction=0.5, step=5, total=4)
    with pytest.raises(ValidationError):
        MetricEvent(step=1, values={"loss": float("inf")})
    with pytest.raises(ValidationError):
        CheckpointEvent(step=1, path="")


@pytest.mark.parametrize(
    "line",
    [
        PREFIX + '{"type":"progress","fraction":1.5}',  # out of range
        PREFIX + '{"type":"progress","fraction":"0.5"}',  # a string is no number (strict)
        PREFIX + '{"type":"progress","fraction":0.5,"percent":50}',  # unknown field
        PREFIX + '{"type":"metric","step":1,"values":{"loss":NaN}}',  # not finite
        PREFIX + '{"type":"metric","values":{"loss":1.0}}',  # missing step
        PREFIX + '{"type":"checkpoint","step":-1,"path":"/x"}',
        PREFIX + '{"type":"status","state":"ok"}',  # unknown type
        PREFIX + '{"fraction":0.5}',  # no type
        PREFIX + '{"type":"progress",',  # not JSON
        PREFIX + "[1, 2]",
        'farm-event/2 {"type":"progress","fraction":0.5}',  # another protocol version
        'farm-event/1{"type":"progress","fraction":0.5}',
    ],
)
def test_a_malformed_event_is_logged_and_ignored(line: str, caplog: pytest.LogCaptureFixture) -> None:
    with caplog.at_level(logging.WARNING, logger="app.jobs.events"):
        assert parse_event(line) is None
    assert any("job event" in r.getMessage() for r in caplog.records)


@pytest.mark.parametrize(
    "line", ['{"progress": 0.5}', '{"step": 5, "total_steps": 10, "loss": 1}', " 45%|####  | 135/300", "", "x"]
)
def test_other_lines_are_no_events(line: str, caplog: pytest.LogCaptureFixture) -> None:
    with caplog.at_level(logging.WARNING, logger="app.jobs.events"):
        assert parse_event(line) is None
    assert not caplog.records


def _job(db: Database, out: Path, argv: list[str], kind: str = JobKind.train) -> int:
    with db.session() as s:
        job = Job(kind=kind, command=argv, out_dir=str(out), params={"variant": "vision-only"})
        s.add(job)
        s.flush()
        return job.id


def test_malformed_events_never_crash_the_manager(
    database: Database, tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    code = (
        f'print({PREFIX!r} + \'{{"type":"progress","fraction":7}}\'); '
        f"print({PREFIX!r} + 'not json at all'); "
        f'print({PREFIX!r} + \'{{"type":"progress","fraction":0.5}}\', flush=True)'
    )
    mgr = JobManager(database)
    with caplog.at_level(logging.WARNING, logger="app.jobs.events"):
        live = mgr.submit(_job(database, tmp_path / "out", [sys.executable, "-c", code]))
        assert live.done.wait(60)
    assert live.status == JobStatus.succeeded
    assert len([r for r in caplog.records if "malformed job event" in r.getMessage()]) == 2
    assert [line for _, line in live.lines_after(0)] == [
        PREFIX + '{"type":"progress","fraction":7}',  # a malformed event stays in the log, for whoever looks
        PREFIX + "not json at all",
    ]


# ---------------------------------------------------------------------------------------- real farm workers
TINY = [
    "tiny_channels=[8,16]",
    "spatial_softmax_num_keypoints=4",
    "down_dims=[16,32,64]",
    "diffusion_step_embed_dim=16",
]


def _train_argv(ds: Path, out: Path, variant: str, steps: int) -> list[str]:
    argv = [sys.executable, "-m", "app.cli.main", "train", "--variant", variant, "--dataset", str(ds)]
    argv += ["--out", str(out), "--steps", str(steps), "--batch-size", "2", "--log-every", "1", "--save-every", "2"]
    argv += ["--val-episodes", "0", "--device", "cpu", "--json"]
    for item in TINY:
        argv += ["--set", item]
    return argv


def test_farm_train_reports_progress_metrics_and_checkpoints(database: Database, tmp_path: Path) -> None:
    ds = write_synthetic_dataset(tmp_path / "ds", "vision-only", 1, 8)
    out = tmp_path / "job"
    mgr = JobManager(database, flush_interval_s=0.05)
    mgr.finishers[JobKind.train] = register_checkpoints
    live = mgr.submit(_job(database, out, _train_argv(ds, out, "vision-only", 4)))
    assert live.done.wait(480), "farm train did not finish"
    with database.session() as s:
        job = s.get(Job, live.job_id)
        assert job is not None and job.status == JobStatus.succeeded, (job.error if job else None, live.lines)
        assert job.progress == 1.0
        assert set(job.metrics) >= {"loss", "grad_norm", "lr", "samples_per_s"}
        assert job.result["step"] == 4 and job.result["variant"] == "vision-only"
        cks = list(s.scalars(select(Checkpoint).where(Checkpoint.job_id == live.job_id).order_by(Checkpoint.step)))
        assert [c.step for c in cks] == [2, 4]
        assert "loss" in cks[-1].metrics
    assert [h["step"] for h in live.history] == [1, 2, 3, 4]
    assert [(c.step, Path(c.path).name) for c in live.checkpoints] == [(2, "step-0000002"), (4, "step-0000004")]
    raw = (out / "job.log").read_text().splitlines()
    progress = [e for e in map(parse_event, raw) if isinstance(e, ProgressEvent)]
    assert [(p.step, p.total, p.fraction) for p in progress] == [(i, 4, i / 4) for i in range(1, 5)]
    # the --json result is still the last line a person sees on standard output, as plain JSON
    assert json.loads([line for line in raw if line.startswith("{")][-1])["step"] == 4


def test_a_failing_farm_worker_sends_an_error_event(database: Database, tmp_path: Path) -> None:
    ds = write_synthetic_dataset(tmp_path / "ds", "vision-only", 1, 8)
    out = tmp_path / "job"
    mgr = JobManager(database)
    live = mgr.submit(_job(database, out, _train_argv(ds, out, "farm", 2)))  # a vision-only dataset
    assert live.done.wait(480)
    assert live.error is not None and live.error.kind == "ConfigurationError"
    assert "vision-only" in live.error.message
    with database.session() as s:
        job = s.get(Job, live.job_id)
        assert job is not None and job.status == JobStatus.failed and job.exit_code == 2
        assert job.error == f"worker exited with code 2: {live.error.message}"
