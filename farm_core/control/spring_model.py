"""A small simulated gripper/arm model for control tests, benchmarks and controller tuning.

This is not the MuJoCo rig (``sim.rig``); it is a fast analytic model that implements the same device
interfaces so the controller and the policy runner can be exercised anywhere:

- :class:`SpringContactGripper`: the motor is a position servo of stiffness ``servo_stiffness_n_per_m``
  (stall force ``servo_max_force_n``) acting on the fingers; an object of width ``object_width_m`` is a
  linear spring of stiffness ``object_stiffness_n_per_m``. The fingers relax towards the static equilibrium
  with time constant ``servo_time_constant_s`` (the XL430's internal PD). The contact force is reported in
  the FEATS sign convention (negative when pressing).
- :class:`SpringTactile`: a tactile sensor twin publishing frames at 25 Hz whose ground-truth grid
  (``grid_gt_n``) carries the contact force spread over a patch.
- :class:`KinematicArm`: a Cartesian arm that moves towards the streamed target at a bounded speed and
  reports an external wrench given by a callback.
- :class:`ManualClock` and :class:`SpringModel`, which advances all of them together, either stepped
  (:meth:`SpringModel.advance`) or in real time on a thread (:meth:`SpringModel.start_realtime`).
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from farm_core.calibration.width_map import WidthMap
from farm_core.clock import Clock, MonotonicClock, s_to_ns
from farm_core.control.rotation import axis_angle_from_matrix, matrix_from_axis_angle
from farm_core.devices.interfaces import Arm, Gripper, TactileSensor
from farm_core.devices.samples import ArmState, FloatArray, GripperState, TactileFrame
from farm_core.errors import ConfigurationError, DeviceError
from farm_core.rig.rig import Rig

#: default calibration of the simulated gripper: 0.09 m open at ~1100 ticks, closed at 2900 ticks
DEFAULT_WIDTH_MAP = WidthMap(ticks_at_zero=2900.0, ticks_per_m=-20000.0, min_width_m=0.0, max_width_m=0.09)


class ManualClock:
    """A clock that only moves when told to (simulation time in nanoseconds)."""

    def __init__(self, t0_ns: int = 0) -> None:
        self._t_ns = int(t0_ns)
        self._lock = threading.Lock()

    def now_ns(self) -> int:
        with self._lock:
            return self._t_ns

    def advance(self, dt_s: float) -> int:
        """Move time forward by ``dt_s`` seconds; return the new time."""
        with self._lock:
            self._t_ns += s_to_ns(dt_s)
            return self._t_ns


@dataclass(frozen=True)
class SpringGripperParams:
    """Physical parameters of :class:`SpringContactGripper` (SI units). ``object_width_m`` None: no object."""

    servo_stiffness_n_per_m: float = 2000.0
    servo_max_force_n: float = 25.0
    servo_time_constant_s: float = 0.02
    object_width_m: float | None = 0.04
    object_stiffness_n_per_m: float = 3000.0
    initial_width_m: float = 0.08

    def __post_init__(self) -> None:
        if min(self.servo_stiffness_n_per_m, self.servo_max_force_n, self.servo_time_constant_s) <= 0:
            raise ConfigurationError("SpringGripperParams: servo stiffness, force and time constant must be > 0")
        if self.object_stiffness_n_per_m <= 0:
            raise ConfigurationError("SpringGripperParams.object_stiffness_n_per_m must be > 0")


class SpringContactGripper(Gripper):
    """A position-servo gripper squeezing a linear-spring object (see the module docstring)."""

    def __init__(
        self,
        name: str = "spring.gripper",
        params: SpringGripperParams | None = None,
        width_map: WidthMap = DEFAULT_WIDTH_MAP,
        clock: Clock | None = None,
    ) -> None:
        super().__init__(name, width_map, clock)
        self.params = params or SpringGripperParams()
        self._lock = threading.Lock()
        self._width_m = self.params.initial_width_m
        self._goal_ticks = width_map.ticks(self.params.initial_width_m)
        self._torque = True
        self._object_width_m = self.params.object_width_m
        self.commands_sent = 0

    def _connect(self) -> None:
        self._publish_state()

    def _disconnect(self) -> None:
        pass

    # -- Gripper interface -------------------------------------------------------------------------
    def set_torque(self, enabled: bool) -> None:
        self.require_connected()
        with self._lock:
            self._torque = bool(enabled)

    def set_goal_position(self, ticks: int) -> None:
        self.require_connected()
        with self._lock:
            self._goal_ticks = int(ticks)
            self.commands_sent += 1

    def present_position(self) -> int:
        self.require_connected()
        with self._lock:
            return round(self.width_map.ticks_at_zero + self.width_map.ticks_per_m * self._width_m)

    def present_load(self) -> float:
        self.require_connected()
        with self._lock:
            return self._servo_force_n(self._width_m) / self.params.servo_max_force_n * 1000.0

    def width(self) -> float:
        """Present finger gap (m) without tick quantisation."""
        self.require_connected()
        with self._lock:
            return self._width_m

    # -- the model ---------------------------------------------------------------------------------
    @property
    def goal_width_m(self) -> float:
        with self._lock:
            return self.width_map.width_m(self._goal_ticks)

    def set_object(self, object_width_m: float | None) -> None:
        """Place (or remove, with None) the object between the fingers."""
        with self._lock:
            self._object_width_m = object_width_m

    def _servo_force_n(self, w: float) -> float:
        """Closing force of the servo at width ``w`` (N, >= 0 pulls closed), clipped to the stall force."""
        if not self._torque:
            return 0.0
        g = self.width_map.width_m(self._goal_ticks)
        p = self.params
        return float(np.clip(p.servo_stiffness_n_per_m * (w - g), -p.servo_max_force_n, p.servo_max_force_n))

    def _equilibrium_m(self) -> float:
        p = self.params
        wm = self.width_map
        if not self._torque:
            return wm.max_width_m  # the springs open the fingers
        g = min(max(wm.width_m(self._goal_ticks), wm.min_width_m), wm.max_width_m)
        w_obj = self._object_width_m
        if w_obj is None or g >= w_obj:
            return g
        km, ko = p.servo_stiffness_n_per_m, p.object_stiffness_n_per_m
        w = (km * g + ko * w_obj) / (km + ko)
        if km * (w - g) > p.servo_max_force_n:
            w = w_obj - p.servo_max_force_n / ko
        return w

    def contact_force_n(self) -> float:
        """Normal contact force on the pad (N, FEATS sign: negative when pressing, 0 without contact)."""
        with self._lock:
            return self._contact_force_locked()

    def _contact_force_locked(self) -> float:
        w_obj = self._object_width_m
        if w_obj is None:
            return 0.0
        return -self.params.object_stiffness_n_per_m * max(0.0, w_obj - self._width_m)

    def advance(self, dt_s: float) -> None:
        """Relax the fingers towards equilibrium for ``dt_s`` seconds and publish a state."""
        with self._lock:
            alpha = 1.0 - math.exp(-dt_s / self.params.servo_time_constant_s)
            self._width_m += (self._equilibrium_m() - self._width_m) * alpha
        if self.connected:
            self._publish_state()

    def _publish_state(self) -> None:
        with self._lock:
            wm = self.width_map
            state = GripperState(
                t_ns=self.clock.now_ns(),
                present_position_ticks=round(wm.ticks_at_zero + wm.ticks_per_m * self._width_m),
                goal_position_ticks=self._goal_ticks,
                present_load=self._servo_force_n(self._width_m) / self.params.servo_max_force_n * 1000.0,
                width_m=self._width_m,
                torque_enabled=self._torque,
                seq=self.sample_count,
            )
        self._publish(state)


#: the contact patch of :class:`SpringTactile` in grid cells (rows, cols), centred on the pad
PATCH_CELLS = (8, 8)


def patch_grid(force_n: tuple[float, float, float], patch: tuple[int, int] = PATCH_CELLS) -> FloatArray:
    """A 3x24x32 force grid carrying (fx, fy, fz) uniformly over a centred patch (sums equal the force)."""
    grid = np.zeros((3, 24, 32))
    rows, cols = patch
    r0, c0 = (24 - rows) // 2, (32 - cols) // 2
    for c in range(3):
        grid[c, r0 : r0 + rows, c0 : c0 + cols] = force_n[c] / (rows * cols)
    return grid


class SpringTactile(TactileSensor):
    """Tactile twin: :meth:`emit` publishes a frame whose ``grid_gt_n`` holds the given contact force."""

    def __init__(self, name: str = "spring.tactile", clock: Clock | None = None, rate_hz: float = 25.0) -> None:
        super().__init__(name, clock)
        self._rate_hz = rate_hz

    @property
    def rate_hz(self) -> float:
        return self._rate_hz

    def _connect(self) -> None:
        pass

    def _disconnect(self) -> None:
        pass

    def emit(self, normal_force_n: float, t_ns: int | None = None) -> TactileFrame:
        """Publish one frame with total normal force ``normal_force_n`` (FEATS sign)."""
        frame = TactileFrame(
            t_ns=self.clock.now_ns() if t_ns is None else t_ns,
            image=None,
            seq=self.sample_count,
            grid_gt_n=patch_grid((0.0, 0.0, normal_force_n)),
        )
        self._publish(frame)
        return frame


WrenchFn = Callable[[FloatArray], FloatArray]


class KinematicArm(Arm):
    """An arm whose end effector moves towards the last target at bounded linear/angular speed.

    ``wrench_fn(T_base_ee) -> (6,)`` gives the external wrench (N, N m) at a pose (default: none).
    """

    def __init__(
        self,
        name: str = "spring.arm",
        clock: Clock | None = None,
        T_base_ee0: FloatArray | None = None,
        max_linear_speed_m_s: float = 0.5,
        max_angular_speed_rad_s: float = 2.0,
        wrench_fn: WrenchFn | None = None,
    ) -> None:
        super().__init__(name, clock)
        self._lock = threading.Lock()
        self._T = np.eye(4) if T_base_ee0 is None else np.array(T_base_ee0, dtype=np.float64)
        self._target = self._T.copy()
        self._v_max = max_linear_speed_m_s
        self._w_max = max_angular_speed_rad_s
        self.wrench_fn = wrench_fn
        self._error: str | None = None
        self.targets_received = 0

    def _connect(self) -> None:
        self._publish_state()

    def _disconnect(self) -> None:
        pass

    def send_target(self, T_base_ee: FloatArray) -> None:
        self.require_connected()
        T = np.asarray(T_base_ee, dtype=np.float64)
        if T.shape != (4, 4):
            raise DeviceError(f"arm target must be a 4x4 pose, got shape {T.shape}")
        with self._lock:
            if self._error is not None:
                raise DeviceError(f"arm '{self.name}' is in error ({self._error}): call recover() first")
            self._target = T.copy()
            self.targets_received += 1

    def current_pose(self) -> FloatArray:
        self.require_connected()
        with self._lock:
            return self._T.copy()

    @property
    def target(self) -> FloatArray:
        with self._lock:
            return self._target.copy()

    def stop(self) -> None:
        with self._lock:
            self._target = self._T.copy()

    @property
    def error(self) -> str | None:
        return self._error

    def recover(self) -> None:
        self._error = None

    def advance(self, dt_s: float) -> None:
        """Move towards the target for ``dt_s`` seconds and publish a state."""
        with self._lock:
            dp = self._target[:3, 3] - self._T[:3, 3]
            dist = float(np.linalg.norm(dp))
            step = self._v_max * dt_s
            if dist > step:
                dp = dp * (step / dist)
            self._T[:3, 3] += dp
            R_err = self._target[:3, :3] @ self._T[:3, :3].T
            rv = axis_angle_from_matrix(R_err)
            ang = float(np.linalg.norm(rv))
            if ang > self._w_max * dt_s:
                rv = rv * (self._w_max * dt_s / ang)
            self._T[:3, :3] = matrix_from_axis_angle(rv) @ self._T[:3, :3]
        if self.connected:
            self._publish_state()

    def _publish_state(self) -> None:
        with self._lock:
            T = self._T.copy()
        wrench = np.zeros(6) if self.wrench_fn is None else np.asarray(self.wrench_fn(T), dtype=np.float64)
        self._publish(ArmState(t_ns=self.clock.now_ns(), T_base_ee=T, wrench_ee=wrench, seq=self.sample_count))


class SpringModel:
    """Advances a :class:`SpringContactGripper`, :class:`SpringTactile` and :class:`KinematicArm` together.

    ``physics_dt_s``: integration step; tactile frames are published every ``1 / tactile.rate_hz``.
    Use :meth:`advance` with a :class:`ManualClock` (stepped simulation), or :meth:`start_realtime` with
    the host clock (a thread advances the model in wall-clock time).
    """

    def __init__(
        self,
        gripper: SpringContactGripper,
        tactile: SpringTactile,
        arm: KinematicArm,
        clock: Clock,
        physics_dt_s: float = 0.005,
    ) -> None:
        self.gripper = gripper
        self.tactile = tactile
        self.arm = arm
        self.clock = clock
        self.physics_dt_s = physics_dt_s
        self._frame_period_ns = s_to_ns(1.0 / tactile.rate_hz)
        self._next_frame_ns = clock.now_ns() + self._frame_period_ns
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._lock = threading.Lock()

    def _physics(self, dt_s: float) -> None:
        self.gripper.advance(dt_s)
        self.arm.advance(dt_s)

    def _maybe_emit(self) -> None:
        now = self.clock.now_ns()
        while now >= self._next_frame_ns:
            self.tactile.emit(self.gripper.contact_force_n(), t_ns=self._next_frame_ns)
            self._next_frame_ns += self._frame_period_ns

    def advance(self, dt_s: float) -> None:
        """Stepped mode: integrate ``dt_s`` seconds (in physics steps) and move the manual clock along."""
        if not isinstance(self.clock, ManualClock):
            raise ConfigurationError("SpringModel.advance needs a ManualClock; use start_realtime() otherwise")
        with self._lock:
            remaining = dt_s
            while remaining > 1e-12:
                h = min(self.physics_dt_s, remaining)
                self.clock.advance(h)
                self._physics(h)
                self._maybe_emit()
                remaining -= h

    def start_realtime(self) -> None:
        """Real-time mode: a daemon thread advances the model on the host clock until :meth:`stop`."""
        if self._thread is not None:
            return
        self._stop.clear()
        self._next_frame_ns = self.clock.now_ns() + self._frame_period_ns
        self._thread = threading.Thread(target=self._realtime_loop, name="spring-model", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        """Stop the real-time thread (no-op in stepped mode)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None

    def _realtime_loop(self) -> None:
        last = self.clock.now_ns()
        while not self._stop.is_set():
            # wake at the next physics step or the next tactile frame, whichever is sooner
            now = self.clock.now_ns()
            wake = min(last + s_to_ns(self.physics_dt_s), self._next_frame_ns)
            if wake > now:
                time.sleep((wake - now) / 1e9)
            now = self.clock.now_ns()
            with self._lock:
                self._physics((now - last) / 1e9)
                last = now
                self._maybe_emit()


def build_spring_rig(
    params: SpringGripperParams | None = None,
    realtime: bool = False,
    T_base_ee0: FloatArray | None = None,
    wrench_fn: WrenchFn | None = None,
    arm_max_linear_speed_m_s: float = 0.5,
) -> tuple[Rig, SpringModel]:
    """A :class:`~farm_core.rig.rig.Rig` with the model's gripper, tactile sensor and arm (not connected).

    ``realtime`` False: a :class:`ManualClock` drives everything (advance with ``model.advance``);
    True: the host clock (start the model thread with ``model.start_realtime()`` after connecting).
    """
    clock: Clock = MonotonicClock() if realtime else ManualClock()
    gripper = SpringContactGripper(params=params, clock=clock)
    tactile = SpringTactile(clock=clock)
    arm = KinematicArm(
        clock=clock, T_base_ee0=T_base_ee0, wrench_fn=wrench_fn, max_linear_speed_m_s=arm_max_linear_speed_m_s
    )
    model = SpringModel(gripper, tactile, arm, clock)
    rig = Rig(
        name="spring-model",
        clock=clock,
        tactile=tactile,
        gripper=gripper,
        arm=arm,
        is_sim=True,
    )
    return rig, model
