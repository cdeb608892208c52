"""Width <-> motor least-squares fit from a slow closing sweep.

The gripper closes in small steps from fully open to closed while the wrist camera measures the finger gap
(ArUco markers 0 and 1, :mod:`farm_core.calibration.aruco_width`). Each step gives a pair (present
position in ticks, measured width in m); a linear least-squares fit ``ticks = ticks_at_zero + ticks_per_m *
width_m`` gives the :class:`WidthMap`. The fit is refused (:class:`CalibrationError`) when the data cannot
determine it: too few samples, too small a width span, a singular design, residuals larger than the
measurement allows, or a slope outside the mechanism's plausible range.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from farm_core.calibration.width_map import WidthMap
from farm_core.devices.interfaces import Gripper
from farm_core.errors import CalibrationError


@dataclass(frozen=True)
class WidthFitConfig:
    """Thresholds of the fit (SI units; ticks per metre for the slope).

    ``max_rms_residual_m``/``max_abs_residual_m``: residuals of width predicted from ticks; ``min_span_m``:
    smallest width range the sweep must cover; ``slope_range``: plausible |ticks_per_m| of the belt drive;
    ``max_condition``: condition-number limit of the normalised design matrix.
    """

    min_samples: int = 6
    min_span_m: float = 0.03
    max_rms_residual_m: float = 0.0015
    max_abs_residual_m: float = 0.004
    slope_range: tuple[float, float] = (2_000.0, 500_000.0)
    max_condition: float = 1e6
    min_width_m: float = 0.0
    max_width_m: float | None = None


@dataclass(frozen=True)
class WidthFitResult:
    """The fitted map and how well it fits (residuals in metres of width)."""

    width_map: WidthMap
    n_samples: int
    rms_residual_m: float
    max_abs_residual_m: float
    span_m: float
    r_squared: float

    def to_json(self) -> dict[str, Any]:
        return {
            "width_map": asdict(self.width_map),
            "n_samples": self.n_samples,
            "rms_residual_m": self.rms_residual_m,
            "max_abs_residual_m": self.max_abs_residual_m,
            "span_m": self.span_m,
            "r_squared": self.r_squared,
        }


def fit_width_map(
    ticks: Sequence[float] | np.ndarray, widths_m: Sequence[float] | np.ndarray, config: WidthFitConfig | None = None
) -> WidthFitResult:
    """Least-squares ``ticks = a + b * width`` from paired samples; raises CalibrationError with advice."""
    cfg = config or WidthFitConfig()
    t = np.asarray(ticks, dtype=np.float64).reshape(-1)
    w = np.asarray(widths_m, dtype=np.float64).reshape(-1)
    if t.shape != w.shape:
        raise CalibrationError(f"width fit: {t.size} motor positions but {w.size} widths")
    ok = np.isfinite(t) & np.isfinite(w)
    t, w = t[ok], w[ok]
    n = int(t.size)
    if n < cfg.min_samples:
        raise CalibrationError(
            f"width fit: only {n} usable samples (need {cfg.min_samples}): keep both finger markers visible "
            "during the sweep and sweep with more steps"
        )
    span = float(w.max() - w.min())
    if span < cfg.min_span_m:
        raise CalibrationError(
            f"width fit: the widths span only {span * 1e3:.1f} mm (need {cfg.min_span_m * 1e3:.0f} mm): sweep from "
            "fully open to closed with nothing between the fingers"
        )
    # normalised design for a meaningful condition number
    wm, ws = float(w.mean()), float(w.std())
    A = np.column_stack([np.ones(n), (w - wm) / ws])
    cond = float(np.linalg.cond(A))
    if not np.isfinite(cond) or cond > cfg.max_condition:
        raise CalibrationError(f"width fit: ill-conditioned (condition number {cond:.3g}); repeat the sweep")
    coef, *_ = np.linalg.lstsq(A, t, rcond=None)
    b = float(coef[1] / ws)
    a = float(coef[0] - b * wm)
    lo, hi = cfg.slope_range
    if not lo <= abs(b) <= hi:
        raise CalibrationError(
            f"width fit: slope {b:.0f} ticks/m is implausible (|slope| within {lo:.0f}..{hi:.0f}): the motor did "
            "not move with the fingers (torque off? belt slipping?) or the marker size is wrong"
        )
    predicted_w = (t - a) / b
    res = w - predicted_w
    rms = float(np.sqrt(np.mean(res**2)))
    worst = float(np.max(np.abs(res)))
    ss_tot = float(np.sum((w - wm) ** 2))
    r2 = 1.0 - float(np.sum(res**2)) / ss_tot if ss_tot > 0 else 0.0
    if rms > cfg.max_rms_residual_m or worst > cfg.max_abs_residual_m:
        raise CalibrationError(
            f"width fit: residuals too large (rms {rms * 1e3:.2f} mm, max {worst * 1e3:.2f} mm; allowed "
            f"{cfg.max_rms_residual_m * 1e3:.2f}/{cfg.max_abs_residual_m * 1e3:.2f} mm): check the marker size and "
            "camera intrinsics, that nothing blocked the fingers, and that the sweep was slow"
        )
    max_w = cfg.max_width_m if cfg.max_width_m is not None else float(w.max())
    wmap = WidthMap(ticks_at_zero=a, ticks_per_m=b, min_width_m=cfg.min_width_m, max_width_m=max_w)
    return WidthFitResult(wmap, n, rms, worst, span, r2)


#: the fewest goals a width sweep has: its open and its closed end
MIN_SWEEP_STEPS = 2


@dataclass(frozen=True)
class SweepConfig:
    """A slow closing sweep: ``steps`` goals from ``open_ticks`` to ``closed_ticks``, ``settle_s`` each."""

    open_ticks: int
    closed_ticks: int
    steps: int = 12
    settle_s: float = 0.4


def sweep_goals(cfg: SweepConfig) -> list[int]:
    """The goal positions of the sweep, open to closed."""
    if cfg.steps < MIN_SWEEP_STEPS:
        raise CalibrationError(f"width sweep needs at least {MIN_SWEEP_STEPS} steps")
    return [round(v) for v in np.linspace(cfg.open_ticks, cfg.closed_ticks, cfg.steps)]


def sweep_step(
    gripper: Gripper, goal_ticks: int, measure_width_m: Callable[[], float | None], settle_s: float
) -> tuple[int, float | None]:
    """Move to ``goal_ticks``, wait ``settle_s``, return (present ticks, measured width or None)."""
    gripper.set_goal_position(goal_ticks)
    time.sleep(settle_s)
    present = gripper.present_position()
    return present, measure_width_m()


def closing_sweep(
    gripper: Gripper,
    measure_width_m: Callable[[], float | None],
    sweep: SweepConfig,
    config: WidthFitConfig | None = None,
) -> WidthFitResult:
    """Run a whole closing sweep on a connected gripper (torque on) and fit the map."""
    gripper.set_torque(True)
    ticks: list[float] = []
    widths: list[float] = []
    for goal in sweep_goals(sweep):
        present, width = sweep_step(gripper, goal, measure_width_m, sweep.settle_s)
        if width is not None:
            ticks.append(present)
            widths.append(width)
    return fit_width_map(ticks, widths, config)
