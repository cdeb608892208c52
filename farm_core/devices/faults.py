"""What a device's driver reports as wrong with it, read without touching the device.

Drivers report a fault in one of two ways: the exception that stopped them, as ``fault``
(:class:`~farm_core.devices.dynamixel.DynamixelGripper` after a bus failure,
:class:`~farm_core.devices.realsense.RealSenseCamera` after missed frames), or a message in ``error``:
a plain attribute (:class:`~farm_core.devices.gelsight.GelSightMini` when its source stops) or the
``error`` of the newest :class:`~farm_core.devices.samples.ArmState` (an arm's reflex). A property named
``error`` is not read: it may ask the device (``FrankyArm.error`` polls the robot), and a status display
must not command hardware.
"""

from __future__ import annotations

from typing import Any


def device_fault(device: Any) -> str | None:
    """The device's reported fault as one message, or None when it reports none (see the module docstring)."""
    fault = getattr(device, "fault", None)
    if isinstance(fault, BaseException):
        return str(fault)
    if not isinstance(getattr(type(device), "error", None), property):
        error = getattr(device, "error", None)
        if isinstance(error, str) and error:
            return error
    latest = getattr(device, "latest_sample", None)
    sample = latest() if callable(latest) else None
    error = getattr(sample, "error", None)
    return error if isinstance(error, str) and error else None
