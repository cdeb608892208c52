"""The Franka driver (franky-control 2.0) against franky-sim, which speaks the libfranka protocol on loopback."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import IO, Any

import pytest

from farm_core.devices.franka import FrankyArm
from farm_core.errors import CommunicationError, ConfigurationError

#: a loopback address of its own so that parallel test runs do not collide
SIM_HOST = "127.0.0.61"
TABLE_HOST = "127.0.0.62"
TABLE_Z_M = 0.49
REPO = Path(__file__).resolve().parents[2]


def _unused_loopback() -> str:
    for last in range(200, 250):
        host = f"127.0.0.{last}"
        with socket.socket() as s:
            s.settimeout(0.2)
            if s.connect_ex((host, 1337)) != 0:
                return host
    raise RuntimeError("no unused loopback address")


def test_no_robot_fails_fast_with_what_to_check() -> None:
    arm = FrankyArm.from_settings("lab.arm", {"ip": _unused_loopback(), "reachability_timeout_s": 0.5})
    t0 = time.monotonic()
    with pytest.raises(CommunicationError, match=r"robot not reachable.*FCI is activated in Desk"):
        arm.connect()
    assert time.monotonic() - t0 < 2.0
    assert not arm.connected


def test_settings_are_validated() -> None:
    with pytest.raises(ConfigurationError, match="relative_dynamics_factor"):
        FrankyArm.from_settings("a", {"relative_dynamics_factor": 1.5})
    with pytest.raises(ConfigurationError, match="realtime"):
        FrankyArm.from_settings("a", {"realtime": "maybe"})
    with pytest.raises(ConfigurationError, match="hostname"):
        FrankyArm.from_settings("a", {"hostname": "x"})


def _drain(stream: IO[str]) -> None:
    for _ in stream:
        pass


def _serve(cmd: list[str]) -> Iterator[None]:
    env = dict(os.environ, MUJOCO_GL="egl")
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env, cwd=REPO)
    try:
        assert proc.stdout is not None
        deadline = time.monotonic() + 60.0
        while time.monotonic() < deadline:
            line = proc.stdout.readline()
            if not line:
                pytest.fail(f"the simulator exited with {proc.wait()}")
            if "Connect to the server" in line:
                break
        # the server goes on writing (warnings, per connection): a pipe nobody reads would block it once full
        threading.Thread(target=_drain, args=(proc.stdout,), name="emulator-output", daemon=True).start()
        yield None
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def _check(*args: str) -> dict[str, Any]:
    # in a child process: libfranka's native threads outlive the robot object (see franky_sim_check)
    cmd = [sys.executable, "-m", "tests.devices.franky_sim_check", *args]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=120, cwd=REPO)
    assert proc.returncode == 0, proc.stderr[-3000:]
    result: dict[str, Any] = json.loads(proc.stdout.strip().splitlines()[-1])
    return result


@pytest.fixture
def franky_sim() -> Iterator[str]:
    pytest.importorskip("franky_sim", reason="franky-sim (PyPI, pinned 1.0.4) is not installed")
    cmd = [sys.executable, "-m", "franky_sim.run_server", "--hostname", SIM_HOST, "--simulator", "mujoco"]
    yield from (SIM_HOST for _ in _serve(cmd))


@pytest.fixture
def franky_sim_table() -> Iterator[str]:
    pytest.importorskip("franky_sim", reason="franky-sim (PyPI, pinned 1.0.4) is not installed")
    cmd = [sys.executable, "-m", "farm_core.devices.emulators.franka_table", "--hostname", TABLE_HOST]
    yield from (TABLE_HOST for _ in _serve([*cmd, "--table-z", str(TABLE_Z_M)]))


def test_streamed_targets_are_tracked_and_stop_holds(franky_sim: str) -> None:
    out = _check(franky_sim)
    assert out["state_matches_pose"] and out["state_error"] is None and out["wrench_shape"] == [6]
    assert out["descent_m"] == pytest.approx(0.04, abs=0.01)
    assert out["rotation_kept"]
    assert "from the current position" in out["far_target"]
    assert out["drift_after_stop_m"] < 0.01 and out["error_after_stop"] is None
    assert out["seq_advanced"] and out["connected_after"] is False


def test_force_reaction_stops_the_arm_until_recovered(franky_sim_table: str) -> None:
    out = _check("reaction", franky_sim_table, str(TABLE_Z_M))
    assert out["start_z_m"] > TABLE_Z_M  # the arm starts above the table and presses down into it
    assert "force/torque reaction" in out["refused"] and "recover" in out["refused"]
    # the table pushes up; the reaction stops the arm at 15 N (some overshoot while it brakes), far below
    # the ~150 N that tracking the last target (8 cm down, 5 cm into the table) would press with
    assert 14.0 < out["max_force_z_n"] < 40.0
    assert out["error"] and out["state_error"] == out["error"]
    assert out["penetration_m"] < 0.012  # stopped near the surface: 15 N / 3000 N/m = 5 mm
    assert out["error_after_recover"] is None and out["error_after_lift"] is None
    # targets are accepted again: the arm rises off the table toward 3 cm above it (slower than real time
    # on a loaded machine, so only the direction is checked)
    assert out["lifted_z_m"] > TABLE_Z_M + 0.005
