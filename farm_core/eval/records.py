"""Rollout records and their files: one JSON (record + force trace), one CSV (trace) per rollout."""

from __future__ import annotations

import csv
import json
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from farm_core.atomic_files import write_json_atomic
from farm_core.errors import DataError


@dataclass
class RolloutRecord:
    """One rollout's outcome.

    ``failure``: the reason when not successful (task-specific text or ``"timeout"``/``"safety: ..."``).
    ``peak_force_n``: the most pressing normal force seen (FEATS sign, so the minimum; 0 with no contact).
    ``duration_s``: simulated (or rig) time; ``wall_s``: host time it took. ``force_t_s``/``force_n``: the
    normal force trace (s since the rollout start, N, FEATS sign).
    """

    index: int
    seed: int
    success: bool
    failure: str | None = None
    steps: int = 0
    duration_s: float = 0.0
    wall_s: float = 0.0
    peak_force_n: float = 0.0
    terminated: bool = False
    truncated: bool = False
    force_t_s: list[float] = field(default_factory=list)
    force_n: list[float] = field(default_factory=list)

    def summary(self) -> dict[str, Any]:
        """The record without its trace (for tables and JSON outputs)."""
        d = asdict(self)
        d.pop("force_t_s")
        d.pop("force_n")
        return d

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> RolloutRecord:
        try:
            return cls(**d)
        except TypeError as err:
            raise DataError(f"not a rollout record: {err}") from err


def peak_force(force_n: Sequence[float]) -> float:
    """Most pressing force of a trace (FEATS sign: its minimum, capped at 0)."""
    return float(min(0.0, float(np.min(force_n)))) if len(force_n) else 0.0


def save_record(record: RolloutRecord, out_dir: str | Path, stem: str | None = None) -> tuple[Path, Path]:
    """Write ``<stem>.json`` (record with trace) and ``<stem>.csv`` (t_s, force_n); returns both paths."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    name = stem or f"rollout_{record.index:03d}"
    jpath = out / f"{name}.json"
    cpath = out / f"{name}.csv"
    write_json_atomic(jpath, record.to_dict(), indent=1, allow_nan=True)
    with cpath.open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["t_s", "force_n"])
        for t, f in zip(record.force_t_s, record.force_n, strict=True):
            w.writerow([f"{t:.6f}", f"{f:.6f}"])
    return jpath, cpath


def load_record(path: str | Path) -> RolloutRecord:
    """Read a record written by :func:`save_record`."""
    p = Path(path)
    try:
        return RolloutRecord.from_dict(json.loads(p.read_text()))
    except (OSError, json.JSONDecodeError) as err:
        raise DataError(f"cannot read rollout record '{p}': {err}") from err
