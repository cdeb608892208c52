"""The experiment's report: the paper's table with our numbers (``report.md``) and its plots."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from farm_core.datasets.schema import VARIANTS
from farm_core.eval.demos import demo_context
from farm_core.eval.records import load_record

if TYPE_CHECKING:
    from farm_core.eval.experiment import ExperimentProfile

#: success rates (%) and the screw W1 (N) the paper reports, per task and variant
PAPER_SUCCESS_PCT: dict[str, dict[str, float]] = {
    "plant": {"farm": 95, "force-aware": 95, "tactile-aware": 65, "vision-only": 85},
    "grape": {"farm": 95, "force-aware": 85, "tactile-aware": 60, "vision-only": 0},
    "screw": {"farm": 100, "force-aware": 10, "tactile-aware": 40, "vision-only": 0},
}
PAPER_W1_SCREW_N: dict[str, float] = {
    "farm": 0.7538,
    "force-aware": 1.6580,
    "tactile-aware": 4.3801,
    "vision-only": 5.0515,
}


def _pct(x: Any) -> str:
    return "—" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{100.0 * float(x):.0f}"


def _cell(r: Mapping[str, Any]) -> str:
    ci = r.get("ci95") or [None, None]
    paper = PAPER_SUCCESS_PCT.get(str(r["task"]), {}).get(str(r["variant"]))
    paper_s = "—" if paper is None else f"{paper:.0f}"
    return f"{_pct(r.get('success_rate'))} [{_pct(ci[0])}–{_pct(ci[1])}] ({paper_s})"


def markdown_report(profile: ExperimentProfile, results: Sequence[Mapping[str, Any]], plots: Sequence[Path]) -> str:
    """The paper's table with our numbers: success rate % [95 % Wilson interval] (paper %), and W1 on screw."""
    variants = list(profile.variants)
    by = {(str(r["task"]), str(r["variant"])): r for r in results}
    n = max((int(r.get("n") or 0) for r in results), default=0)
    lines = [
        f"# FARM in simulation — profile `{profile.name}`",
        "",
        f"{profile.demos_per_task} expert demonstrations per task, policy preset `{profile.train_preset}`"
        + (f" ({profile.train_steps} training steps)" if profile.train_steps is not None else "")
        + f", {n} rollout(s) per policy"
        + (f" of at most {profile.rollout_max_s:g} s" if profile.rollout_max_s is not None else "")
        + ".",
        "",
        "## Success rate (%)",
        "",
        "Ours [95 % Wilson interval] (paper).",
        "",
        "| task | " + " | ".join(variants) + " |",
        "| --- | " + " | ".join("---" for _ in variants) + " |",
    ]
    for task in profile.tasks:
        cells = [_cell(by[(task, v)]) if (task, v) in by else "—" for v in variants]
        lines.append(f"| {task} | " + " | ".join(cells) + " |")
    lines += ["", "## Wasserstein-1 on screw tightening (N)", "", "Ours (paper); equal-mass weighting.", ""]
    lines += ["| | " + " | ".join(variants) + " |", "| --- | " + " | ".join("---" for _ in variants) + " |"]
    if "screw" in profile.tasks:
        cells = []
        for v in variants:
            r = by.get(("screw", v))
            ours = "—" if r is None or r.get("w1_n") is None else f"{float(r['w1_n']):.4f}"
            paper = PAPER_W1_SCREW_N.get(v)
            cells.append(f"{ours} ({paper:.4f})" if paper is not None else ours)
        lines.append("| W1 | " + " | ".join(cells) + " |")
    else:
        lines.append("| W1 | " + " | ".join("—" for _ in variants) + " |")
    if profile.name == "smoke":
        lines += [
            "",
            "> The `smoke` profile proves the plumbing only: its policies are trained for a handful of steps on a few "
            "short demonstrations and evaluated on short rollouts, so its numbers say nothing about the method.",
        ]
    if plots:
        lines += ["", "## Plots", ""] + [f"![{p.stem}]({p.as_posix()})" for p in plots]
    return "\n".join(lines) + "\n"


def write_experiment_plots(root: Path, profile: ExperimentProfile, results: Sequence[Mapping[str, Any]]) -> list[Path]:
    """``plots/success_rates.png`` (ours vs paper) and, per task, ``plots/<task>_force_ecdf.png`` (the
    demonstrations' and each variant's rollout force distributions with their W1)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    from farm_core.eval.plots import plot_force_ecdf

    out = root / "plots"
    out.mkdir(parents=True, exist_ok=True)
    paths: list[Path] = []
    by = {(str(r["task"]), str(r["variant"])): r for r in results}
    fig = Figure(figsize=(3.2 * len(profile.tasks), 3.6))
    FigureCanvasAgg(fig)
    x = np.arange(len(profile.variants))
    for i, task in enumerate(profile.tasks):
        ax = fig.add_subplot(1, len(profile.tasks), i + 1)
        ours = [
            100.0 * float(by[(task, v)].get("success_rate") or 0.0) if (task, v) in by else 0.0
            for v in profile.variants
        ]
        paper = [PAPER_SUCCESS_PCT.get(task, {}).get(v, 0.0) for v in profile.variants]
        ax.bar(x - 0.2, ours, 0.4, label="ours")
        ax.bar(x + 0.2, paper, 0.4, label="paper", alpha=0.6)
        ax.set_xticks(x, list(profile.variants), rotation=30, ha="right", fontsize=7)
        ax.set_ylim(0, 105)
        ax.set_title(task)
        if i == 0:
            ax.set_ylabel("success rate (%)")
            ax.legend(fontsize=7)
    p = out / "success_rates.png"
    fig.savefig(p, dpi=110, bbox_inches="tight")
    paths.append(p)
    for task in profile.tasks:
        groups: dict[str, list[Any]] = {}
        w1: dict[str, float] = {}
        ds = root / "datasets" / task
        demo_src = next(
            (ds / v for v in ("farm", "force-aware", *VARIANTS) if (ds / v / "dataset.zarr").is_dir()), None
        )
        ctx = demo_context(demo_src) if demo_src is not None else None
        if ctx is not None and ctx.forces:
            groups["demonstrations"] = list(ctx.forces)
        for v in profile.variants:
            rdir = root / "eval" / task / v / "rollouts"
            traces = [load_record(f).force_n for f in sorted(rdir.glob("rollout_*.json"))] if rdir.is_dir() else []
            traces = [t for t in traces if t]
            if traces:
                groups[v] = traces
                r = by.get((task, v))
                if r is not None and r.get("w1_n") is not None:
                    w1[v] = float(r["w1_n"])
        if any(groups.values()):
            paths.append(
                plot_force_ecdf(
                    groups, out / f"{task}_force_ecdf.png", title=f"{task}: normal force distributions", w1_n=w1
                )
            )
    return paths
