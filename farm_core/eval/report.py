"""Writing an evaluation to a folder: per-rollout JSON/CSV/PNG traces, the force ECDF, ``summary.json``."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy.typing as npt

from farm_core.atomic_files import write_json_atomic
from farm_core.eval.plots import plot_force_ecdf, plot_force_trace
from farm_core.eval.records import RolloutRecord, save_record
from farm_core.eval.rollouts import EvalSummary, summarize


def write_evaluation(
    records: Sequence[RolloutRecord],
    out_dir: str | Path,
    demo_forces: Sequence[npt.ArrayLike] | None = None,
    label: str = "rollouts",
    plots: bool = True,
) -> EvalSummary:
    """Write ``rollouts/rollout_NNN.{json,csv,png}``, ``force_ecdf.png`` (with demos if given) and
    ``summary.json`` under ``out_dir``; returns the summary (its dict is what ``summary.json`` holds)."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    traces_dir = out / "rollouts"
    for rec in records:
        save_record(rec, traces_dir)
        if plots and rec.force_n:
            plot_force_trace(rec, traces_dir / f"rollout_{rec.index:03d}.png")
    summary = summarize(records, demo_forces)
    if plots:
        groups: dict[str, list[npt.ArrayLike]] = {}
        if demo_forces is not None:
            groups["demonstrations"] = list(demo_forces)
        groups[label] = [r.force_n for r in records if r.force_n]
        if any(len(v) for v in groups.values()):
            w1 = {label: summary.w1_n} if summary.w1_n is not None else None
            plot_force_ecdf(groups, out / "force_ecdf.png", w1_n=w1)
    write_json_atomic(out / "summary.json", summary.to_dict(), indent=1, allow_nan=True)
    return summary
