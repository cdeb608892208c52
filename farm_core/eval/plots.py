"""PNG plots (matplotlib's Agg canvas, no display needed): weighted force ECDFs and force traces."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
import numpy.typing as npt
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from farm_core.eval.metrics import equal_mass_samples, weighted_ecdf
from farm_core.eval.records import RolloutRecord


def _save(fig: Figure, path: str | Path) -> Path:
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    FigureCanvasAgg(fig)
    fig.savefig(p, dpi=120, bbox_inches="tight")
    return p


def plot_force_ecdf(
    groups: Mapping[str, Sequence[npt.ArrayLike]],
    path: str | Path,
    title: str = "Weighted empirical force distributions",
    w1_n: Mapping[str, float] | None = None,
) -> Path:
    """One equal-mass weighted ECDF step curve per group (label -> force trajectories, N); PNG at ``path``.

    ``w1_n`` (label -> W1 to the demonstrations) is appended to the legend labels when given.
    """
    fig = Figure(figsize=(6.0, 4.0))
    ax = fig.add_subplot(1, 1, 1)
    for label, trajs in groups.items():
        nonempty = [t for t in trajs if len(t)]  # type: ignore[arg-type]
        if not nonempty:
            continue
        x, cdf = weighted_ecdf(*equal_mass_samples(nonempty))
        text = label if not w1_n or label not in w1_n else f"{label} (W1 = {w1_n[label]:.3f} N)"
        ax.step(np.r_[x[0], x], np.r_[0.0, cdf], where="post", label=text)
    ax.set_xlabel("normal force F_z (N, negative = pressing)")
    ax.set_ylabel("weighted empirical CDF")
    ax.set_ylim(0.0, 1.02)
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    ax.set_title(title)
    return _save(fig, path)


def plot_force_trace(record: RolloutRecord, path: str | Path, title: str | None = None) -> Path:
    """The rollout's normal force over time, titled with its outcome; PNG at ``path``."""
    fig = Figure(figsize=(6.0, 3.0))
    ax = fig.add_subplot(1, 1, 1)
    ax.plot(record.force_t_s, record.force_n, lw=1.2)
    ax.axhline(0.0, color="k", lw=0.5)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("F_z (N)")
    outcome = "success" if record.success else f"failure: {record.failure or 'unknown'}"
    ax.set_title(title or f"rollout {record.index} (seed {record.seed}): {outcome}")
    ax.grid(True, alpha=0.3)
    return _save(fig, path)
