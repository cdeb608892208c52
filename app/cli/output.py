"""Reporting conventions of the ``farm`` command.

With ``--json`` a command prints exactly one JSON object as the last line of standard output; progress
and logs go to standard error. Run as a server job, a command also prints typed events
(:mod:`app.jobs.events`) on standard output, the result among them.
"""

from __future__ import annotations

import json
import sys
from typing import Any

import numpy as np

from app.jobs.events import EventWriter


def _default(obj: Any) -> Any:
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if hasattr(obj, "__fspath__"):
        return str(obj)
    raise TypeError(f"not JSON serialisable: {type(obj).__name__}")


def emit(result: dict[str, Any], as_json: bool) -> None:
    """Print ``result``: one JSON line with ``as_json``, else an indented human-readable form (after its
    result event when the command runs as a job)."""
    events = EventWriter.from_env()
    if events.enabled:
        events.result(json.loads(json.dumps(result, default=_default)))
    if as_json:
        sys.stdout.write(json.dumps(result, default=_default, separators=(",", ":")) + "\n")
    else:
        sys.stdout.write(json.dumps(result, default=_default, indent=2) + "\n")
    sys.stdout.flush()


def progress(message: str) -> None:
    """A progress line on standard error."""
    sys.stderr.write(message + "\n")
    sys.stderr.flush()
