"""Scheduling of the live view's own threads."""

from __future__ import annotations

import contextlib
import os
import threading


def lower_priority(nice: int) -> None:
    """Lower the calling thread's scheduling priority by ``nice`` steps (Linux: per thread; 0: unchanged)."""
    if nice <= 0:
        return
    with contextlib.suppress(AttributeError, OSError):
        tid = threading.get_native_id()
        os.setpriority(os.PRIO_PROCESS, tid, os.getpriority(os.PRIO_PROCESS, tid) + nice)
