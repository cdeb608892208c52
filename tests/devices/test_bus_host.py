"""The emulated rig's bus host process: the DYNAMIXEL and OptiTrack drivers against it, its commands, its end."""

from __future__ import annotations

import json
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from farm_core.devices.dynamixel import DynamixelGripper
from farm_core.devices.emulators.child_process import EmulatorProcess
from farm_core.devices.optitrack import OptiTrackPose
from farm_core.errors import DeviceError

RATE_HZ = 100.0


def _track(path: Path) -> Path:
    """A 1 s pose track at 100 Hz: the body moves 1 mm along x per sample; untracked from 0.5 s to 0.6 s."""
    n = int(RATE_HZ)
    t_s = np.arange(n) / RATE_HZ
    position = np.stack([0.3 + 0.001 * np.arange(n), np.full(n, 0.1), np.full(n, 0.9)], axis=1)
    quat = np.tile([0.0, 0.0, 0.0, 1.0], (n, 1))
    tracked = ~((t_s >= 0.5) & (t_s < 0.6))
    np.savez(path, t_s=t_s, position_m=position, quaternion_xyzw=quat, tracked=tracked)
    return path


@pytest.fixture
def host(tmp_path: Path) -> Iterator[tuple[EmulatorProcess, dict[str, object]]]:
    spec = {"pose_file": str(_track(tmp_path / "pose.npz")), "pose_rate_hz": RATE_HZ, "rigid_body": "umi"}
    spec["initial_position_ticks"] = 1000
    argv = [sys.executable, "-m", "farm_core.devices.emulators.bus_host", json.dumps(spec)]
    proc = EmulatorProcess("bus", argv, tmp_path / "bus.log")
    ready = json.loads(proc.start(lambda line: line.startswith('{"ready"'), timeout_s=120))
    try:
        yield proc, ready
    finally:
        proc.stop()


def test_drivers_run_against_the_host_and_its_commands_act(host: tuple[EmulatorProcess, dict[str, object]]) -> None:
    proc, ready = host
    gripper = DynamixelGripper.from_settings("emu.gripper", {"port": ready["gripper_port"], "latency_timer_ms": 100})
    pose = OptiTrackPose.from_settings("emu.pose", {"command_port": ready["natnet_command_port"], "rigid_body": "umi"})
    with gripper, pose:
        assert gripper.read(timeout_s=2.0).present_position_ticks == 1000
        assert json.loads(proc.request("register torque_enable")) == {"ok": True, "value": 1}
        gripper.set_goal_position(1400)
        deadline = time.monotonic() + 5.0
        while abs(gripper.read(timeout_s=2.0).present_position_ticks - 1400) > 3 and time.monotonic() < deadline:
            pass
        assert abs(json.loads(proc.request("register present_position"))["value"] - 1400) <= 3
        samples = [pose.read(timeout_s=2.0) for _ in range(150)]
        x = np.array([s.position_m[0] for s in samples if s.tracked])
        assert np.all(np.isin(np.round((x - 0.3) * 1000), np.arange(100)))  # only the recorded positions
        assert any(not s.tracked for s in samples)  # the track's untracked tenth of a second
        assert json.loads(proc.request("stall pose")) == {"ok": True}
        time.sleep(0.2)
        with pytest.raises(DeviceError):
            while True:
                pose.read(timeout_s=0.5)
        proc.request("resume pose")
        assert pose.read(timeout_s=2.0).seq > samples[-1].seq
        assert json.loads(proc.request("unplug gripper")) == {"ok": True}
        with pytest.raises(DeviceError):
            deadline = time.monotonic() + 5.0
            while time.monotonic() < deadline:
                gripper.read(timeout_s=0.5)
        assert gripper.fault is not None
    assert json.loads(proc.request("jump"))["ok"] is False


def test_the_host_ends_when_its_standard_input_closes(host: tuple[EmulatorProcess, dict[str, object]]) -> None:
    proc, _ = host
    child = proc._proc
    assert child is not None and child.stdin is not None
    child.stdin.close()  # what the owner's death does
    assert child.wait(timeout=10) == 0
