"""Contract cases for the real drivers, each on its protocol emulator (real bytes, host clock).

Time passes in real time here: ``advance`` lets the emulator stream and sleeps, ``stall`` makes the
emulator (or the playback) stop delivering for a while; the driver then sees no new samples.
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path
from typing import Any

from farm_core.devices.dynamixel import DynamixelGripper
from farm_core.devices.emulators.dynamixel_pty import XL430Emulator
from farm_core.devices.emulators.natnet_server import NatNetServer, NatNetServerConfig, RigidBodyState
from farm_core.devices.emulators.realsense_bag import write_recording
from farm_core.devices.optitrack import OptiTrackPose
from farm_core.devices.realsense import RealSenseCamera
from farm_core.errors import DeviceError
from tests.contract.harness import DeviceCase, Harness

_RECORDING: list[Path] = []


def _let_run(dev: Any, dt: float) -> None:
    """Sleep ``dt`` with the device streaming, then wait for one more sample so the newest one is fresh
    even when a loaded machine delays the driver's threads."""
    time.sleep(dt)
    if dev.connected:
        n = dev.sample_count
        deadline = time.monotonic() + 2.0
        while dev.sample_count == n and time.monotonic() < deadline:
            time.sleep(0.001)


def _drain(dev: Any, period_s: float) -> None:
    """Consume the samples that were already on their way when the emulator stopped (the test's thread)."""
    while dev.connected:
        try:
            dev.read(timeout_s=3 * period_s)
        except DeviceError:
            return


_TMP = tempfile.TemporaryDirectory(prefix="farm-contract-rs-")


def _recording() -> Path:
    if not _RECORDING:
        _RECORDING.append(write_recording(Path(_TMP.name) / "d405.db3", n_frames=60, serial="000000000405"))
    return _RECORDING[0]


def _gripper() -> Harness:
    emu = XL430Emulator(initial_position=900).start()
    g = DynamixelGripper.from_settings(
        "hw.gripper", {"port": emu.port, "latency_timer_ms": 100, "torque_on_connect": False}
    )

    def advance(dt: float) -> None:
        g.resume_polling()
        _let_run(g, dt)

    def stall(dt: float) -> None:
        t_end = time.monotonic() + dt
        g.pause_polling()
        _drain(g, 1 / 50)
        time.sleep(max(0.0, t_end - time.monotonic()))

    return Harness(g, advance, stall, emu.stop, sample_period_s=1 / 50, position_tolerance_ticks=3)


def _pose() -> Harness:
    srv = NatNetServer(NatNetServerConfig(bodies=[RigidBodyState(4, "gripper", position_m=(0.2, 0.1, 1.0))])).start()
    dev = OptiTrackPose.from_settings("hw.pose", {"command_port": srv.command_port, "rigid_body": "gripper"})

    def advance(dt: float) -> None:
        srv.streaming = True
        _let_run(dev, dt)

    def stall(dt: float) -> None:
        t_end = time.monotonic() + dt
        srv.streaming = False
        _drain(dev, 1 / 120)
        time.sleep(max(0.0, t_end - time.monotonic()))

    return Harness(dev, advance, stall, srv.stop, sample_period_s=1 / 120)


def _camera() -> Harness:
    cam = RealSenseCamera.from_settings(
        "hw.camera", {"serial": "000000000405", "playback_file": str(_recording()), "repeat_playback": True}
    )

    def playback(action: str) -> None:
        pipe = cam._pipeline  # the playback device is the emulator here
        if pipe is not None:
            getattr(pipe.get_active_profile().get_device().as_playback(), action)()

    def advance(dt: float) -> None:
        playback("resume")
        _let_run(cam, dt)

    def stall(dt: float) -> None:
        t_end = time.monotonic() + dt
        playback("pause")
        # frames already inside librealsense's queues still arrive after the pause
        _drain(cam, 1 / 30)
        time.sleep(max(0.0, t_end - time.monotonic()))

    return Harness(cam, advance, stall, lambda: None, sample_period_s=1 / 30)


CASES: list[DeviceCase] = [
    DeviceCase("dynamixel-xl430-emulator", "gripper", _gripper),
    DeviceCase("optitrack-natnet-emulator", "pose", _pose),
    DeviceCase("realsense-playback", "camera", _camera),
]

# No arm case: libfranka keeps native threads (and GIL traffic) alive after a robot is released, which
# slows every later test in the process; tests/devices/test_franka.py drives FrankyArm against franky-sim
# in a child process instead.
