"""What a contract case provides: a device plus ways to make time pass for it.

``cases_*.py`` modules in this folder each define ``CASES: list[DeviceCase]``; the conftest collects them
all and runs every contract test of ``test_device_contract.py`` over the cases of the matching kind. A
real driver's case wraps the driver on its protocol emulator; a simulated case wraps a SimWorld.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any


@dataclass
class Harness:
    """One device under test and its environment.

    ``advance(dt_s)``: let ``dt_s`` of device time pass with the device streaming (sim: step the world;
    emulator: let it run). ``stall(dt_s)``: let ``dt_s`` of device time pass with no new samples (the
    emulator pauses, the sim world steps without publishing). ``close()``: free everything (the device may
    still be connected). ``provoke_error()``: arm only, drive the arm into its error/reflex state.
    ``position_tolerance_ticks``: gripper only, how close present must get to goal on a free stroke.
    """

    device: Any
    advance: Callable[[float], None]
    stall: Callable[[float], None]
    close: Callable[[], None]
    sample_period_s: float
    provoke_error: Callable[[], None] | None = None
    position_tolerance_ticks: int = 10


@dataclass
class DeviceCase:
    """A named way to build a :class:`Harness` for a device of ``kind``."""

    id: str
    kind: str
    make: Callable[[], Harness]
