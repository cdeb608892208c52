"""A discrete PID controller with output limits and a clamped integral (anti-windup).

``u = kp * e + ki * I + kd * de/dt`` with ``I = sum(e * dt)``. Anti-windup: after every update the integral
is clamped so that the integral term ``ki * I`` stays inside ``[output_min, output_max]`` (the actuator
limits), and the total output is clamped to the same range. The controller is sign-agnostic: callers
choose what a positive output means (see :mod:`farm_core.control.dual_mode`).
"""

from __future__ import annotations

from dataclasses import dataclass

from farm_core.errors import ConfigurationError


@dataclass(frozen=True, slots=True)
class PIDConfig:
    """Gains and limits. Units follow the loop: for the gripper force loop ``e`` is in N and ``u`` in m,
    so ``kp`` is m/N, ``ki`` m/(N s), ``kd`` m s/N; ``output_min``/``output_max`` are in units of ``u``."""

    kp: float
    ki: float
    kd: float
    output_min: float
    output_max: float

    def __post_init__(self) -> None:
        if not self.output_max > self.output_min:
            raise ConfigurationError(f"PID output_max ({self.output_max}) must exceed output_min ({self.output_min})")
        if min(self.kp, self.ki, self.kd) < 0.0:
            raise ConfigurationError("PID gains must be >= 0; choose the output's direction in the caller")

    @property
    def integral_bounds(self) -> tuple[float, float]:
        """Bounds of the integral state ``I`` such that ``ki * I`` stays within the output limits."""
        if self.ki == 0.0:
            return (0.0, 0.0)
        return (self.output_min / self.ki, self.output_max / self.ki)


@dataclass(slots=True)
class PIDTerms:
    """The terms of the last update (for logging and the live view)."""

    error: float = 0.0
    p: float = 0.0
    i: float = 0.0
    d: float = 0.0
    output: float = 0.0
    saturated: bool = False


class PID:
    """Discrete PID; call :meth:`update` once per control step with the error and the step length."""

    def __init__(self, config: PIDConfig) -> None:
        self.config = config
        self._integral = 0.0
        self._prev_error: float | None = None
        self.last = PIDTerms()

    @property
    def integral(self) -> float:
        """The integral state ``I`` (units of error x s), always within ``config.integral_bounds``."""
        return self._integral

    def reset(self, integral: float = 0.0) -> None:
        """Forget the error history; start with integral state ``integral`` (clamped to its bounds)."""
        lo, hi = self.config.integral_bounds
        self._integral = min(max(integral, lo), hi)
        self._prev_error = None
        self.last = PIDTerms()

    def preload_output(self, output: float) -> None:
        """Bumpless transfer: set the integral so that, at zero error, the output equals ``output``
        (clamped to the limits)."""
        c = self.config
        self.reset(output / c.ki if c.ki > 0.0 else 0.0)

    def update(self, error: float, dt_s: float) -> float:
        """Advance by one step of ``dt_s`` seconds with ``error``; return the clamped output."""
        if dt_s <= 0.0:
            raise ConfigurationError(f"PID step needs dt_s > 0, got {dt_s}")
        c = self.config
        lo, hi = c.integral_bounds
        self._integral = min(max(self._integral + error * dt_s, lo), hi)
        derivative = 0.0 if self._prev_error is None else (error - self._prev_error) / dt_s
        self._prev_error = error
        p = c.kp * error
        i = c.ki * self._integral
        d = c.kd * derivative
        raw = p + i + d
        out = min(max(raw, c.output_min), c.output_max)
        self.last = PIDTerms(error=error, p=p, i=i, d=d, output=out, saturated=out != raw)
        return out
