"""The dual-mode gripper controller of the FARM paper, and the two baseline gripper schemes.

Scheme ``"dual"`` (FARM and force-aware policies), one :meth:`DualModeController.step` per tactile frame
(25 Hz):

- the estimated total normal force (FEATS sign: negative when pressing) is smoothed by a moving average
  over ``filter_window`` frames;
- if BOTH the target force and the filtered estimate are strictly below ``contact_threshold_n`` (-0.5 N)
  the controller is in **force** mode: PID on ``e = F_est - F_target``; the PID output ``u`` (m) is
  turned into a width increment ``dw = -u`` that is added to the current width and sent to the motor as a
  position command. Gains are positive, so squeezing too hard (``F_est < F_target``, ``e < 0``) opens the
  gripper and squeezing too little (``e > 0``) closes it;
- otherwise it is in **width** mode: the target width goes straight to the motor's position controller.

Scheme ``"width"`` (tactile-aware baseline): always width mode. Scheme ``"binary"`` (vision-only baseline):
a closed/open target drives the gripper fully closed or fully open.

Widths become motor ticks through the gripper's :class:`~farm_core.calibration.width_map.WidthMap`
(:meth:`Gripper.set_width`). Targets may be set from another thread (the policy tick) while
:meth:`step` runs on the tactile thread.
"""

from __future__ import annotations

import threading
from collections import deque
from dataclasses import dataclass, field
from enum import StrEnum
from typing import Literal

from farm_core.control.pid import PID, PIDConfig
from farm_core.devices.interfaces import Gripper
from farm_core.errors import ConfigurationError

Scheme = Literal["dual", "width", "binary"]
SCHEMES: tuple[Scheme, ...] = ("dual", "width", "binary")


class GripperMode(StrEnum):
    """What the controller did in its last step (shown in the live view)."""

    IDLE = "idle"  # no target yet: nothing commanded
    WIDTH = "width"
    FORCE = "force"
    BINARY = "binary"


@dataclass(frozen=True)
class DualModeConfig:
    """Parameters of the gripper controller (SI units; forces in the FEATS sign convention).

    ``contact_threshold_n``: force mode needs target and filtered estimate strictly below this.
    ``filter_window``: moving-average length over tactile frames for the force estimate.
    ``rate_hz``: nominal step rate (the tactile frame rate), used when ``step`` gets no ``dt_s``.
    ``kp_m_per_n``, ``ki_m_per_n_s``, ``kd_m_s_per_n``: PID gains (>= 0) from force error to width.
    ``max_width_increment_m``: actuator limit of the force loop: ``|dw|`` per step, and the bound of the
    integral term (anti-windup).
    ``width_base``: what the increment is added to: ``"measured"`` (the present finger gap, as the paper
    does) or ``"commanded"`` (the previous goal width).
    ``bumpless_transfer``: on entering force mode preload the integral with the squeeze already commanded
    (present width minus previous goal), so the switch does not release the object.
    ``binary_threshold``: a binary target >= this means closed.
    ``closed_width_m``/``open_width_m``: binary goals; None means the width map's mechanical limits.
    """

    contact_threshold_n: float = -0.5
    filter_window: int = 3
    rate_hz: float = 25.0
    kp_m_per_n: float = 2.0e-4
    ki_m_per_n_s: float = 4.0e-3
    kd_m_s_per_n: float = 0.0
    max_width_increment_m: float = 0.01
    width_base: Literal["measured", "commanded"] = "measured"
    bumpless_transfer: bool = True
    binary_threshold: float = 0.5
    closed_width_m: float | None = None
    open_width_m: float | None = None

    def __post_init__(self) -> None:
        if self.filter_window < 1:
            raise ConfigurationError("DualModeConfig.filter_window must be >= 1")
        if self.rate_hz <= 0:
            raise ConfigurationError("DualModeConfig.rate_hz must be > 0")
        if self.max_width_increment_m <= 0:
            raise ConfigurationError("DualModeConfig.max_width_increment_m must be > 0")
        if self.contact_threshold_n > 0:
            raise ConfigurationError(
                "DualModeConfig.contact_threshold_n must be <= 0 (FEATS sign: pressing forces are negative)"
            )
        if self.width_base not in ("measured", "commanded"):
            raise ConfigurationError("DualModeConfig.width_base must be 'measured' or 'commanded'")

    def pid_config(self) -> PIDConfig:
        """The force loop's PID: output ``u`` in metres, limited to +-``max_width_increment_m``."""
        return PIDConfig(
            kp=self.kp_m_per_n,
            ki=self.ki_m_per_n_s,
            kd=self.kd_m_s_per_n,
            output_min=-self.max_width_increment_m,
            output_max=self.max_width_increment_m,
        )


@dataclass(frozen=True, slots=True)
class ControllerStatus:
    """Snapshot of the controller after a step (for logs, recordings and the live view).

    ``goal_width_m``/``goal_ticks`` are what was sent to the motor (None when nothing was sent);
    ``error_n`` and ``integral_n_s`` are those of the force loop (0 outside force mode).
    """

    t_ns: int
    mode: GripperMode
    scheme: Scheme
    target_width_m: float | None
    target_force_n: float | None
    force_raw_n: float
    force_filtered_n: float
    error_n: float
    integral_n_s: float
    width_increment_m: float
    goal_width_m: float | None
    goal_ticks: int | None


@dataclass
class _Targets:
    width_m: float | None = None
    force_n: float | None = None
    closed: bool | None = None
    seq: int = 0


@dataclass
class _Filter:
    window: int
    values: deque[float] = field(default_factory=deque)

    def push(self, x: float) -> float:
        self.values.append(x)
        while len(self.values) > self.window:
            self.values.popleft()
        return sum(self.values) / len(self.values)


class DualModeController:
    """Gripper controller for one :class:`Gripper` (see the module docstring for the law)."""

    def __init__(self, gripper: Gripper, config: DualModeConfig | None = None, scheme: Scheme = "dual") -> None:
        if scheme not in SCHEMES:
            raise ConfigurationError(f"unknown gripper scheme '{scheme}' (expected one of {', '.join(SCHEMES)})")
        self.gripper = gripper
        self.config = config or DualModeConfig()
        self.scheme: Scheme = scheme
        self.pid = PID(self.config.pid_config())
        self._lock = threading.Lock()
        self._targets = _Targets()
        self._filter = _Filter(self.config.filter_window)
        self._mode = GripperMode.IDLE
        self._last_goal_m: float | None = None
        self._status = ControllerStatus(0, GripperMode.IDLE, scheme, None, None, 0.0, 0.0, 0.0, 0.0, 0.0, None, None)

    # -- targets (policy thread) -------------------------------------------------------------------
    def set_target(self, width_m: float, force_n: float | None = None) -> None:
        """New continuous target: grip width (m) and, for the dual scheme, grip force (N, FEATS sign)."""
        with self._lock:
            self._targets = _Targets(
                float(width_m), None if force_n is None else float(force_n), None, self._targets.seq + 1
            )

    def set_binary_target(self, closed: bool | float) -> None:
        """Binary target (vision-only): ``closed`` as bool, or a policy value compared to ``binary_threshold``."""
        is_closed = bool(closed) if isinstance(closed, bool) else float(closed) >= self.config.binary_threshold
        with self._lock:
            self._targets = _Targets(None, None, is_closed, self._targets.seq + 1)

    # -- state (any thread) ------------------------------------------------------------------------
    @property
    def mode(self) -> GripperMode:
        """The mode of the last step."""
        return self._mode

    def status(self) -> ControllerStatus:
        """The snapshot of the last step."""
        return self._status

    def reset(self) -> None:
        """Forget targets, filter and integral (start of a rollout)."""
        with self._lock:
            self._targets = _Targets()
        self._filter = _Filter(self.config.filter_window)
        self.pid.reset()
        self._mode = GripperMode.IDLE
        self._last_goal_m = None

    # -- the law (tactile thread) ------------------------------------------------------------------
    def _binary_goal(self, closed: bool) -> float:
        wm = self.gripper.width_map
        if closed:
            return wm.min_width_m if self.config.closed_width_m is None else self.config.closed_width_m
        return wm.max_width_m if self.config.open_width_m is None else self.config.open_width_m

    def step(self, force_est_n: float, dt_s: float | None = None, t_ns: int | None = None) -> ControllerStatus:
        """One control step with the newest force estimate (total normal force, N, FEATS sign).

        Sends at most one position command to the gripper and returns the new status. ``dt_s`` defaults
        to ``1 / rate_hz``; ``t_ns`` (the tactile frame's time) defaults to the gripper's clock.
        """
        cfg = self.config
        dt = 1.0 / cfg.rate_hz if dt_s is None else float(dt_s)
        stamp = self.gripper.clock.now_ns() if t_ns is None else int(t_ns)
        with self._lock:
            tg = self._targets
        f_raw = float(force_est_n)
        f_filt = self._filter.push(f_raw)
        error = 0.0
        increment = 0.0
        goal: float | None
        if self.scheme == "binary" or tg.closed is not None:
            if tg.closed is None:
                goal, mode = None, GripperMode.IDLE
            else:
                goal, mode = self._binary_goal(tg.closed), GripperMode.BINARY
        elif tg.width_m is None:
            goal, mode = None, GripperMode.IDLE
        elif (
            self.scheme == "dual"
            and tg.force_n is not None
            and tg.force_n < cfg.contact_threshold_n
            and f_filt < cfg.contact_threshold_n
        ):
            mode = GripperMode.FORCE
            present_m = self.gripper.width()
            if self._mode != GripperMode.FORCE:
                if cfg.bumpless_transfer and self._last_goal_m is not None:
                    # u = -dw; the squeeze already commanded is dw0 = goal - present
                    self.pid.preload_output(present_m - self._last_goal_m)
                else:
                    self.pid.reset()
            error = f_filt - tg.force_n
            increment = -self.pid.update(error, dt)
            base = present_m if cfg.width_base == "measured" or self._last_goal_m is None else self._last_goal_m
            goal = base + increment
        else:
            goal, mode = tg.width_m, GripperMode.WIDTH
        ticks: int | None = None
        if goal is not None:
            wm = self.gripper.width_map
            goal = min(max(goal, wm.min_width_m), wm.max_width_m)
            ticks = self.gripper.set_width(goal)
            self._last_goal_m = goal
        self._mode = mode
        self._status = ControllerStatus(
            t_ns=stamp,
            mode=mode,
            scheme=self.scheme,
            target_width_m=tg.width_m,
            target_force_n=tg.force_n,
            force_raw_n=f_raw,
            force_filtered_n=f_filt,
            error_n=error,
            integral_n_s=self.pid.integral if mode == GripperMode.FORCE else 0.0,
            width_increment_m=increment,
            goal_width_m=goal,
            goal_ticks=ticks,
        )
        return self._status
