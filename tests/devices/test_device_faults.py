"""``device_fault``: what a real driver reports as wrong, read from it without commanding the device."""

from __future__ import annotations

import time
from pathlib import Path

import cv2
import numpy as np

from farm_core.devices.dynamixel import DynamixelGripper
from farm_core.devices.emulators.dynamixel_pty import XL430Emulator
from farm_core.devices.faults import device_fault
from farm_core.devices.gelsight import GelSightMini


def _wait_for_fault(device: object, timeout_s: float = 10.0) -> str | None:
    deadline = time.monotonic() + timeout_s
    while (fault := device_fault(device)) is None and time.monotonic() < deadline:
        time.sleep(0.05)
    return fault


def test_a_gripper_whose_cable_is_pulled_reports_its_bus_fault() -> None:
    with XL430Emulator() as emu:
        gripper = DynamixelGripper.from_settings("hw.gripper", {"port": emu.port, "latency_timer_ms": 100})
        with gripper:
            gripper.read(timeout_s=2.0)
            assert device_fault(gripper) is None
            emu.unplug()
            fault = _wait_for_fault(gripper)
            assert fault is not None and "hw.gripper" in fault and fault == str(gripper.fault)


def test_a_tactile_source_that_ends_reports_it(tmp_path: Path) -> None:
    for i in range(3):
        cv2.imwrite(str(tmp_path / f"{i:05d}.png"), np.full((240, 320, 3), 40 * i, np.uint8))
    settings = {"source": str(tmp_path / "%05d.png"), "raw": False, "loop": False, "rate_hz": 25.0}
    with GelSightMini.from_settings("hw.tactile", settings) as gel:
        gel.read(timeout_s=2.0)
        fault = _wait_for_fault(gel)
        assert fault is not None and "stopped delivering frames" in fault
        assert gel.latest_sample() is not None
