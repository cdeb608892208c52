"""Files that are the only copy of something (episode metadata, experiment markers, evaluation results,
estimator configs, training metrics) are replaced whole: a reader, or the next start after a crash or a
power cut, sees the old file or the new one, never a truncated one."""

from __future__ import annotations

import contextlib
import json
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any


def write_text_atomic(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` through a temporary file in the same folder that is flushed to disk and
    renamed over ``path``; the folder's entry is synced too, so the rename survives a power cut."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        with open(tmp, "w") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise
    dir_fd = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(dir_fd)
    finally:
        os.close(dir_fd)


def write_json_atomic(
    path: Path,
    data: Any,
    indent: int = 2,
    allow_nan: bool = False,
    default: Callable[[Any], Any] | None = None,
) -> None:
    """:func:`write_text_atomic` of ``data`` as JSON (a final newline)."""
    write_text_atomic(path, json.dumps(data, indent=indent, allow_nan=allow_nan, default=default) + "\n")
