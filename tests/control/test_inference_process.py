"""Policy inference in a spawned child process: same chunks as in-process, errors reported, runner drives it."""

from __future__ import annotations

import os
import signal
from typing import Any

import numpy as np
import pytest

from farm_core.control.actions import ActionLayout
from farm_core.control.inference_process import InferenceProcessError, ProcessChunkPolicy
from farm_core.control.scripted import DelayedPolicy, GoToPolicy
from farm_core.datasets.schema import STATE
from tests.control.spring_runs import run_realtime_on_spring_model, start_pose


class FailingPolicy:
    """Raises on every call (a policy bug)."""

    def predict_chunk(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        raise RuntimeError("shape mismatch in the U-Net")


def broken_factory() -> Any:
    raise FileNotFoundError("checkpoint 'missing.safetensors' not found")


def _obs() -> dict[str, np.ndarray]:
    state = np.zeros((2, 11), np.float32)
    state[:, 2:5] = (0.5, 0.0, 0.3)
    state[:, 5] = 1.0  # 6D rotation of the identity: first two columns
    state[:, 9] = 1.0
    return {STATE: state}


def test_child_returns_the_same_chunk_as_the_policy_in_process() -> None:
    layout = ActionLayout.for_variant("farm")
    goal = start_pose()
    goal[:3, 3] = (0.55, 0.02, 0.3)
    local = GoToPolicy(layout, goal, width_m=0.02, force_n=-2.0)
    with ProcessChunkPolicy(GoToPolicy, layout, goal, width_m=0.02, force_n=-2.0) as remote:
        assert remote.description == "GoToPolicy"
        chunk = remote.predict_chunk(_obs())
        assert remote.last_inference_s is not None and remote.last_inference_s >= 0.0
        np.testing.assert_array_equal(chunk, local.predict_chunk(_obs()))
    assert not remote.alive


def test_policy_errors_and_start_failures_are_reported() -> None:
    with ProcessChunkPolicy(FailingPolicy) as remote:
        with pytest.raises(InferenceProcessError, match="shape mismatch in the U-Net"):
            remote.predict_chunk(_obs())
        assert remote.alive  # one failed call does not take the process down
    with pytest.raises(InferenceProcessError, match=r"could not build its policy.*missing.safetensors"):
        ProcessChunkPolicy(broken_factory)


def test_a_dead_child_fails_the_next_call_clearly() -> None:
    layout = ActionLayout.for_variant("farm")
    remote = ProcessChunkPolicy(GoToPolicy, layout, start_pose())
    try:
        pid = remote._proc.pid
        assert pid is not None
        os.kill(pid, signal.SIGKILL)
        remote._proc.join(5.0)
        with pytest.raises(InferenceProcessError, match=r"not running|died"):
            remote.predict_chunk(_obs())
    finally:
        remote.close()


def test_realtime_runner_with_inference_in_a_child_process() -> None:
    layout = ActionLayout.for_variant("farm")
    goal = start_pose()
    goal[:3, 3] = (0.55, 0.0, 0.3)
    inner = GoToPolicy(layout, goal, speed_m_s=0.05, width_m=0.03, force_n=-3.0)
    with ProcessChunkPolicy(DelayedPolicy, inner, 0.3) as remote:
        res, model = run_realtime_on_spring_model(remote, layout, duration_s=2.5)
    assert res.reason == "duration", res.error
    assert res.chunks >= 2
    assert res.ticks_waiting_on_inference == 0
    assert all(idx >= 2 for _, idx, _ in res.executed)  # 0.3 s in the child: rows 0..2 were past
    assert model.gripper.contact_force_n() == pytest.approx(-3.0, abs=0.5)
