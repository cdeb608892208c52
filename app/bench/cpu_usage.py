"""CPU readings for the benchmarks: a process's CPU time, per thread and per thread name, and the machine's
idle and stolen shares."""

from __future__ import annotations

import threading
from typing import Any

import psutil


def cpu_s(proc: psutil.Process) -> float:
    """CPU seconds (user + system) of ``proc`` so far."""
    c = proc.cpu_times()
    return float(c.user + c.system)


def thread_cpu_s(proc: psutil.Process, exclude: set[int]) -> dict[int, float]:
    """CPU seconds (user + system) of each thread of ``proc`` whose id is not in ``exclude``."""
    return {t.id: float(t.user_time + t.system_time) for t in proc.threads() if t.id not in exclude}


def recorder_thread_ids() -> set[int]:
    """OS thread ids of the recorder's threads running now (named ``rec-*``, see farm_core.recording)."""
    return {t.native_id for t in threading.enumerate() if t.name.startswith("rec-") and t.native_id is not None}


def cpu_by_thread_name(before: dict[int, float], after: dict[int, float], elapsed_s: float) -> dict[str, float]:
    """Cores used per Python thread name between two :func:`thread_cpu_s` readings; threads Python did not
    start (OpenVINO's and OpenCV's workers, Mesa's rasteriser) are summed under ``native``."""
    names = {t.native_id: t.name for t in threading.enumerate() if t.native_id is not None}
    out: dict[str, float] = {}
    for tid, cpu in after.items():
        name = names.get(tid, "native")
        out[name] = out.get(name, 0.0) + (cpu - before.get(tid, 0.0)) / elapsed_s
    return {k: round(v, 3) for k, v in sorted(out.items(), key=lambda kv: -kv[1]) if v >= 0.0005}


def host_cpu_shares(before: Any, after: Any) -> dict[str, float | None]:
    """Shares of the machine's CPU time between two ``psutil.cpu_times()`` readings that were idle (with
    I/O wait where reported) and stolen (None where the platform does not report it)."""
    # Linux counts guest time inside user time as well
    counted = [f for f in after._fields if f not in ("guest", "guest_nice")]
    total = sum(getattr(after, f) - getattr(before, f) for f in counted)

    def share(*fields: str) -> float | None:
        present = [f for f in fields if f in counted]
        if total <= 0 or not present:
            return None
        return sum(getattr(after, f) - getattr(before, f) for f in present) / total

    return {"idle": share("idle", "iowait"), "steal": share("steal")}
