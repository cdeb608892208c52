"""The job worker protocol: typed events a ``farm`` command prints while it runs as a server job.

A job worker (``farm train``, ``farm dataset build``, ``farm eval`` started by
:class:`app.services.jobs.JobManager`) reports what it does as events, one per line on standard output,
each line the fixed marker :data:`PREFIX` followed by one JSON object whose ``type`` names the event::

    farm-event/1 {"type":"progress","fraction":0.25,"step":50,"total":200,"message":"train"}
    farm-event/1 {"type":"metric","step":50,"values":{"loss":0.31,"lr":0.0001}}
    farm-event/1 {"type":"checkpoint","step":50,"path":"/data/jobs/3/checkpoints/step-0000050"}
    farm-event/1 {"type":"error","kind":"ConfigurationError","message":"--steps must be >= 1"}
    farm-event/1 {"type":"result","data":{"checkpoint":"...","last_loss":0.2}}

The marker keeps events apart from everything else a worker prints (tqdm bars, logs, the ``--json``
result), and its version (``/1``) changes when an event changes incompatibly. The job manager reads only
these lines (:func:`parse_event`); every other line is log. Validation is strict: unknown types, extra
or missing fields, a fraction outside [0, 1] or a non-finite number make the line malformed, and a
malformed event is logged and skipped, never trusted.

Library code never emits events: it takes callbacks (``Trainer.run(on_metrics=, on_checkpoint=)``,
``build_dataset(on_episode=)``, ``evaluate_checkpoint(on_rollout=)``) and the command wires them to an
:class:`EventWriter`, which writes nothing unless the process runs as a job (:data:`JOB_ENV` is set).
"""

from __future__ import annotations

import logging
import math
import os
import sys
import threading
from collections.abc import Mapping
from pathlib import Path
from typing import IO, Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, TypeAdapter, ValidationError, model_validator

log = logging.getLogger(__name__)

#: environment variable naming the job in its worker process; set, the worker emits events
JOB_ENV = "FARM_JOB_ID"
#: protocol version, part of every event line's marker
VERSION = 1
#: what every event line starts with (then one JSON object)
PREFIX = f"farm-event/{VERSION} "
_MARKER = "farm-event/"


class _Event(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False, strict=True)


class ProgressEvent(_Event):
    """How far the job is: ``fraction`` of the work done, optionally ``step`` of ``total``."""

    type: Literal["progress"] = "progress"
    fraction: float = Field(ge=0.0, le=1.0)
    step: int | None = Field(default=None, ge=0)
    total: int | None = Field(default=None, ge=1)
    message: str | None = None

    @model_validator(mode="after")
    def _step_within_total(self) -> ProgressEvent:
        if self.step is not None and self.total is not None and self.step > self.total:
            raise ValueError(f"step {self.step} is past total {self.total}")
        return self

    @classmethod
    def of(cls, step: int, total: int, message: str | None = None) -> ProgressEvent:
        """Progress at ``step`` of ``total`` (``total`` >= 1)."""
        return cls(fraction=min(1.0, max(0.0, step / total)), step=step, total=total, message=message)


class MetricEvent(_Event):
    """Numeric metrics at ``step`` (a training record: loss, learning rate, throughput, ...)."""

    type: Literal["metric"] = "metric"
    step: int = Field(ge=0)
    values: dict[str, float]

    @classmethod
    def of(cls, step: int, record: Mapping[str, Any]) -> MetricEvent:
        """The finite numbers of ``record`` (booleans, None, text and NaN left out; ``step`` apart)."""
        values = {
            k: float(v)
            for k, v in record.items()
            if k != "step" and isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)
        }
        return cls(step=step, values=values)


class CheckpointEvent(_Event):
    """A checkpoint folder the job wrote, and its step."""

    type: Literal["checkpoint"] = "checkpoint"
    step: int = Field(ge=0)
    path: str = Field(min_length=1)


class ErrorEvent(_Event):
    """Why the job fails: ``kind`` is the error's class (``ConfigurationError``, ``DataError``, ...)."""

    type: Literal["error"] = "error"
    kind: str = Field(min_length=1)
    message: str


class ResultEvent(_Event):
    """The command's result (what ``--json`` prints), once, as the job ends well."""

    type: Literal["result"] = "result"
    data: dict[str, Any]


Event = Annotated[
    ProgressEvent | MetricEvent | CheckpointEvent | ErrorEvent | ResultEvent,
    Field(discriminator="type"),
]
_EVENT: TypeAdapter[Event] = TypeAdapter(Event)


def format_event(event: Event) -> str:
    """The event's line (without the newline)."""
    return PREFIX + event.model_dump_json()


def parse_event(line: str) -> Event | None:
    """The event on ``line``; None for any other line, and for a malformed event (logged as a warning)."""
    text = line.strip()
    if not text.startswith(_MARKER):
        return None
    version, _, body = text[len(_MARKER) :].partition(" ")
    if version != str(VERSION):
        log.warning(
            "ignoring a job event of protocol version %r (this server reads %d): %.200s", version, VERSION, text
        )
        return None
    try:
        return _EVENT.validate_json(body.strip())
    except ValidationError as err:
        problems = "; ".join(f"{'.'.join(str(p) for p in e['loc']) or 'line'}: {e['msg']}" for e in err.errors())
        log.warning("ignoring a malformed job event (%s): %.200s", problems, text)
        return None


class EventWriter:
    """Writes events for the job manager; writes nothing when the process is not a job's worker.

    ``EventWriter.from_env()`` is what commands use; pass ``stream`` to write elsewhere than standard
    output, as tests do. Thread-safe; every event is flushed at once.
    """

    def __init__(self, stream: IO[str] | None = None, enabled: bool = True) -> None:
        self._stream = stream
        self.enabled = enabled
        self._lock = threading.Lock()

    @classmethod
    def from_env(cls, environ: Mapping[str, str] | None = None) -> EventWriter:
        env = os.environ if environ is None else environ
        return cls(enabled=bool(env.get(JOB_ENV)))

    def emit(self, event: Event) -> None:
        if not self.enabled:
            return
        line = format_event(event) + "\n"
        with self._lock:
            stream = self._stream if self._stream is not None else sys.stdout
            stream.write(line)
            stream.flush()

    def progress(self, step: int, total: int, message: str | None = None) -> None:
        self.emit(ProgressEvent.of(step, max(1, total), message))

    def metric(self, step: int, record: Mapping[str, Any]) -> None:
        self.emit(MetricEvent.of(step, record))

    def checkpoint(self, step: int, path: str | Path) -> None:
        self.emit(CheckpointEvent(step=step, path=str(path)))

    def error(self, err: BaseException | str, kind: str | None = None) -> None:
        name = type(err).__name__ if isinstance(err, BaseException) else "error"
        self.emit(ErrorEvent(kind=kind or name, message=str(err)))

    def result(self, data: Mapping[str, Any]) -> None:
        self.emit(ResultEvent(data=dict(data)))
