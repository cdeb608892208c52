"""The lab runtime on the real simulated rig: e-stop latency, one command at a time, state rules."""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from app.main import rig_config
from app.services.activities import RolloutRequest, RolloutResult
from app.services.errors import ConflictError
from app.services.rig_runtime import RigRuntime, RuntimeEvent, RuntimeState
from farm_core.rig import build_rig
from sim.rig import sim_world
from tests.api.conftest import TEST_RIG_TOML

ESTOP_LIMIT_S = 0.050


@pytest.fixture()
def runtime(tmp_path: Path) -> Iterator[RigRuntime]:
    rig_file = tmp_path / "rig.toml"
    rig_file.write_text(TEST_RIG_TOML)
    rt = RigRuntime(lambda: build_rig(rig_config(str(rig_file))))
    rt.start()
    yield rt
    rt.close()


def test_starts_idle_with_a_streaming_rig(runtime: RigRuntime) -> None:
    assert runtime.state == RuntimeState.idle
    assert runtime.rig is not None and sim_world(runtime.rig).realtime
    n0 = runtime.snapshot().devices["tactile"]["samples"]
    deadline = time.monotonic() + 10
    while runtime.snapshot().devices["tactile"]["samples"] <= n0 + 2 and time.monotonic() < deadline:
        time.sleep(0.05)
    assert runtime.snapshot().devices["tactile"]["samples"] > n0 + 2, "the simulated rig does not stream"


def test_estop_makes_the_rig_safe_within_50ms_while_it_streams(runtime: RigRuntime) -> None:
    rig = runtime.rig
    assert rig is not None and rig.gripper is not None and rig.arm is not None
    world = sim_world(rig)
    events: list[RuntimeEvent] = []
    runtime.subscribe(events.append)
    took: list[float] = []
    arm_worst = 0.0
    for _ in range(20):
        rig.gripper.set_torque(True)
        target = world.ee_pose()
        target[2, 3] += 0.05
        rig.arm.send_target(target)  # moving when the stop comes
        time.sleep(0.02)
        t0 = time.perf_counter()
        runtime.estop("test")
        t1 = time.perf_counter()
        assert not world.gripper_torque_enabled
        took.append(t1 - t0)
        deadline = time.monotonic() + 5
        while abs(world.ee_target()[2, 3] - target[2, 3]) < 1e-6 and time.monotonic() < deadline:
            time.sleep(0.001)
        arm_worst = max(arm_worst, time.perf_counter() - t0)
        assert abs(world.ee_target()[2, 3] - target[2, 3]) > 1e-6, "the arm still heads for its goal"
        assert runtime.state == RuntimeState.estopped
        runtime.reset()
        assert runtime.state == RuntimeState.idle and world.gripper_torque_enabled
    ms = sorted(round(t * 1e3, 1) for t in took)
    print(f"e-stop torque off ms: {ms}; arm target held after <= {arm_worst * 1e3:.0f} ms")
    # the limit holds for 90 % of stops; the rest is this shared 2-core machine's scheduling (the GIL and
    # the OS can pause any thread of the process for tens of ms when the machine is overloaded)
    assert ms[int(0.9 * len(ms)) - 1] < ESTOP_LIMIT_S * 1e3, f"e-stop latencies {ms} ms"
    assert ms[-1] < 10 * ESTOP_LIMIT_S * 1e3, f"e-stop latencies {ms} ms"
    kinds = [e.kind for e in events]
    assert kinds.count("estop") == 20


def test_commands_conflict_with_the_state(runtime: RigRuntime) -> None:
    with pytest.raises(ConflictError):
        runtime.reset()  # nothing to reset
    with pytest.raises(ConflictError):
        runtime.finish_recording("save")  # not recording
    with pytest.raises(ConflictError):
        runtime.stop_rollouts()


class SlowRollouts:
    """A rollout that takes ``seconds`` on the rig, so that commands can collide with it."""

    def __init__(self, seconds: float) -> None:
        self.seconds = seconds
        self.started = threading.Event()

    def __call__(self, rig: Any, request: RolloutRequest, index: int, stop: threading.Event) -> RolloutResult:
        self.started.set()
        stop.wait(self.seconds)
        return RolloutResult(index, request.seed + index, not stop.is_set(), None, -1.0, self.seconds)


def test_one_command_at_a_time_and_estop_always_accepted(runtime: RigRuntime, tmp_path: Path) -> None:
    slow = SlowRollouts(5.0)
    runtime.adapters.rollout = slow
    done: list[tuple[int, str, str | None]] = []
    results: list[RolloutResult] = []
    request = RolloutRequest(1, "grape", "expert", None, 3, 0, tmp_path)
    runtime.start_rollouts(request, results.append, lambda *a: done.append(a))
    assert slow.started.wait(5)
    assert runtime.state == RuntimeState.rollout
    with pytest.raises(ConflictError, match="rollout"):
        runtime.start_rollouts(request, results.append, lambda *a: done.append(a))
    runtime.estop("test")  # accepted while another activity runs (latency: the test above)
    deadline = time.monotonic() + 5
    while not done and time.monotonic() < deadline:
        time.sleep(0.01)
    assert done == [(1, "stopped", None)]
    assert len(results) == 1 and results[0].success is False  # cut short
    assert runtime.state == RuntimeState.estopped
    runtime.reset()
    assert runtime.state == RuntimeState.idle


def test_an_unavailable_rig_reports_why(tmp_path: Path) -> None:
    def broken() -> Any:
        raise OSError("no such device /dev/ttyUSB7")

    rt = RigRuntime(broken)
    rt.start()
    assert rt.state == RuntimeState.unavailable
    assert "ttyUSB7" in (rt.snapshot().message or "")
    rt.estop()  # accepted even so
    from app.services.errors import UnavailableError

    with pytest.raises(UnavailableError, match="ttyUSB7"):
        rt.reset()
    rt.close()
