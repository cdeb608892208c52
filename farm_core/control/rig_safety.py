"""The safety pieces a rollout on a hardware rig adds to the policy runner.

* :class:`LoggedSafetyLimits`: the runner's :class:`~farm_core.control.safety.SafetyLimits` that also
  reports every target it was handed and what it sent (so the episode logs each clamp);
* :class:`SqueezeCappedController`: the dual-mode controller whose force target never asks for more
  squeeze than ``max_squeeze_n`` (FEATS sign: targets below ``-max_squeeze_n`` are raised to it);
* :class:`RolloutGuard`: the runner's ``done`` callback, called at every policy tick: it ends the rollout
  when the operator says so or the run stops, and raises (so the runner stops safely, with the reason)
  when a camera or tactile frame is older than ``max_sensor_age_s`` or a device's driver reports a fault.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from farm_core.control.dual_mode import DualModeController
from farm_core.control.observation import RigSnapshot
from farm_core.control.safety import ClampReport, SafetyLimits
from farm_core.devices.faults import device_fault
from farm_core.errors import DeviceError, SafetyError
from farm_core.rig.rig import Rig

FloatArray = npt.NDArray[np.float64]
ClampFn = Callable[[FloatArray, FloatArray, ClampReport], None]


class StaleSensorError(SafetyError):
    """A sensor's newest frame is older than the rollout allows."""


@dataclass
class LoggedSafetyLimits(SafetyLimits):
    """:class:`SafetyLimits` that calls ``on_target(requested, sent, report)`` for every target (4x4, base)."""

    on_target: ClampFn | None = None

    def clamp_target(
        self, T_target: npt.ArrayLike, T_previous: npt.ArrayLike | None, dt_s: float
    ) -> tuple[FloatArray, ClampReport]:
        """As :meth:`SafetyLimits.clamp_target`, then report the requested and the clamped target."""
        T_safe, report = super().clamp_target(T_target, T_previous, dt_s)
        if self.on_target is not None:
            self.on_target(np.asarray(T_target, dtype=np.float64), T_safe, report)
        return T_safe, report


class SqueezeCappedController(DualModeController):
    """A :class:`DualModeController` whose force targets are capped at ``max_squeeze_n`` newtons of squeeze
    (None: no cap). ``capped`` counts the targets it raised."""

    max_squeeze_n: float | None = None
    capped = 0

    def set_target(self, width_m: float, force_n: float | None = None) -> None:
        """Set the width (m) and force (N, FEATS sign) targets, the force limited to ``-max_squeeze_n``."""
        cap = self.max_squeeze_n
        if cap is not None and force_n is not None and force_n < -cap:
            force_n = -cap
            self.capped += 1
        super().set_target(width_m, force_n)


#: failure codes of a rollout the guard or the runner ended (a rollout's ``failure`` column)
STALE_CODES = {"camera": "stale_camera", "tactile": "stale_tactile"}
FAULT_CODES = {"camera": "camera_fault", "tactile": "tactile_fault", "gripper": "gripper_fault", "arm": "arm_error"}


class RolloutGuard:
    """The ``done`` callback of a hardware rollout (see the module docstring).

    ``ended_by`` says who ended it (``"operator"``, ``"stop"``), ``fault`` the failure code and message
    of the check that stopped it; both stay None while the rollout runs.
    """

    def __init__(self, rig: Rig, max_sensor_age_s: float, end: threading.Event, stop: threading.Event) -> None:
        self.rig = rig
        self.max_age_ns = int(max_sensor_age_s * 1e9)
        self.end = end
        self.stop = stop
        self.ended_by: str | None = None
        self.fault: tuple[str, str] | None = None

    def _raise(self, code: str, message: str, error: type[Exception]) -> None:
        self.fault = (code, message)
        raise error(message)

    def check_devices(self) -> None:
        """Raise :class:`DeviceError` for a device whose driver reports a fault, :class:`StaleSensorError`
        for a camera or tactile frame older than the limit."""
        devices = self.rig.devices()
        for kind, dev in devices.items():
            fault = device_fault(dev)
            if fault is not None and kind in FAULT_CODES:
                self._raise(FAULT_CODES[kind], f"{kind} '{dev.name}': {fault}", DeviceError)
        for kind in ("camera", "tactile"):
            if kind not in devices:
                continue
            dev = devices[kind]
            sample = dev.latest_sample()
            age_ns = dev.clock.now_ns() - sample.t_ns if sample is not None else None
            if age_ns is None or age_ns > self.max_age_ns:
                age = "no frame yet" if age_ns is None else f"its newest frame is {age_ns / 1e6:.0f} ms old"
                self._raise(
                    STALE_CODES[kind],
                    f"{kind} '{dev.name}' stopped delivering: {age} (limit {self.max_age_ns / 1e6:.0f} ms)",
                    StaleSensorError,
                )

    def __call__(self, snapshot: RigSnapshot) -> bool:
        """True when the rollout should end now; raises when a sensor or device is not fit to go on."""
        if self.stop.is_set():
            self.ended_by = "stop"
            return True
        if self.end.is_set():
            self.ended_by = "operator"
            return True
        self.check_devices()
        return False
