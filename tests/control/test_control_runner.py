"""The policy runner on the analytic spring model rig: stale actions dropped, concurrency, safety stop."""

from __future__ import annotations

import math

import numpy as np
import pytest

from farm_core.control.actions import ActionLayout, ChunkPolicy
from farm_core.control.dual_mode import GripperMode
from farm_core.control.observation import VariantObservationBuilder
from farm_core.control.runner import PolicyRunner
from farm_core.control.runner_config import RunnerConfig
from farm_core.control.safety import SafetyConfig, SafetyLimits
from farm_core.control.schedule import ActionSchedule
from farm_core.control.scripted import DelayedPolicy, GoToPolicy
from farm_core.control.spring_model import SpringGripperParams, build_spring_rig
from farm_core.datasets.schema import ACTION_NAMES, STATE
from farm_core.errors import ConfigurationError, DataError
from tests.control.spring_runs import run_realtime_on_spring_model, start_pose

DT_NS = 100_000_000  # 0.1 s


def test_schedule_drops_actions_whose_time_has_passed_on_arrival() -> None:
    s = ActionSchedule(0.1)
    chunk = np.arange(16 * 2, dtype=float).reshape(16, 2)
    # observation at t=1.0 s, chunk arrives at 1.35 s: actions at 1.0, 1.1, 1.2, 1.3 are in the past
    rep = s.load(1_000_000_000, chunk, now_ns=1_350_000_000, n_steps=8)
    assert (rep.kept, rep.dropped) == (4, 4)
    first = s.pop_due(1_400_000_000)
    assert first is not None and first.index == 4 and first.t_ns == 1_400_000_000
    np.testing.assert_array_equal(first.action, chunk[4])
    # a tick that comes late skips the action whose slot passed instead of executing it late
    late = s.pop_due(1_560_000_000)
    assert late is not None and late.index == 6
    assert s.dropped_on_tick == 1 and s.dropped == 5
    # before the next slot opens nothing is due
    assert s.pop_due(1_640_000_000) is None
    assert s.remaining() == 1
    # a new chunk replaces what is left of the old one
    s.load(1_600_000_000, chunk + 100, now_ns=1_600_000_000, n_steps=3)
    nxt = s.pop_due(1_600_000_000)
    assert nxt is not None and nxt.chunk_id == 1 and nxt.index == 0


def test_schedule_with_latency_and_offset() -> None:
    s = ActionSchedule(0.1)
    rep = s.load(0, np.zeros((16, 11)), now_ns=0, n_steps=16, offset_steps=1, latency_ns=250_000_000)
    assert rep.dropped == 2  # actions at 0.1, 0.2 are before now + latency = 0.25
    assert s.pop_due(300_000_000) is not None


def _runner(policy: ChunkPolicy, cfg: RunnerConfig, variant: str = "force-aware", **rig_kw: object):  # type: ignore[no-untyped-def]
    rig, model = build_spring_rig(T_base_ee0=start_pose(), **rig_kw)  # type: ignore[arg-type]
    rig.connect()
    layout = ActionLayout.for_variant(variant)
    runner = PolicyRunner(rig, policy, layout, VariantObservationBuilder(variant), config=cfg)  # type: ignore[arg-type]
    return rig, model, runner


@pytest.mark.parametrize("latency_s", [0.0, 0.3, 0.75])
def test_stepped_runner_never_executes_stale_actions(latency_s: float) -> None:
    goal = start_pose()
    goal[:3, 3] = (0.6, 0.05, 0.25)
    layout = ActionLayout.for_variant("force-aware")
    policy = GoToPolicy(layout, goal, speed_m_s=0.05, width_m=0.03, force_n=-4.0)
    cfg = RunnerConfig(simulated_inference_latency_s=latency_s)
    rig, model, runner = _runner(policy, cfg)
    res = runner.run_stepped(model.advance, duration_s=6.0)
    assert res.reason == "duration", res.error
    dt = cfg.dt_s
    assert res.actions_executed > 0
    for _chunk_id, index, lateness_s in res.executed:
        assert -dt / 2 <= lateness_s < dt / 2
        # actions due before the chunk existed were dropped, not executed late
        assert index * dt >= latency_s - 1e-9
    first_rows: dict[int, int] = {}
    for chunk_id, index, _ in res.executed:
        first_rows.setdefault(chunk_id, index)
    assert min(first_rows.values()) == math.ceil(latency_s / dt - 1e-9)
    if latency_s > 0:
        assert res.actions_dropped > 0
    assert res.ticks_waiting_on_inference == 0
    # the plan was followed: the arm arrived (0.1 m at 0.05 m/s) and the gripper holds the force
    np.testing.assert_allclose(rig.arm.current_pose()[:3, 3], goal[:3, 3], atol=2e-3)
    assert runner.controller.mode == GripperMode.FORCE
    assert rig.gripper.contact_force_n() == pytest.approx(-4.0, abs=0.2)
    assert res.control_steps == pytest.approx(6.0 * 25, abs=2)


def test_stepped_runner_counts_starvation_when_inference_is_too_slow() -> None:
    layout = ActionLayout.for_variant("tactile-aware")
    policy = GoToPolicy(layout, start_pose(), n_actions=4)
    cfg = RunnerConfig(n_action_steps=4, simulated_inference_latency_s=1.0, prefetch_margin_steps=0)
    _, model, runner = _runner(policy, cfg, "tactile-aware")
    res = runner.run_stepped(model.advance, duration_s=4.0)
    # chunks of 4 actions (0.57 s) with 1 s latency: every action is already past on arrival
    assert res.actions_executed == 0
    assert res.actions_dropped == 4 * res.chunks
    assert res.ticks_waiting_on_inference > 0


def test_realtime_runner_inference_runs_concurrently() -> None:
    goal = start_pose()
    goal[:3, 3] = (0.55, 0.0, 0.3)
    layout = ActionLayout.for_variant("farm")
    inner = GoToPolicy(layout, goal, speed_m_s=0.05, width_m=0.03, force_n=-3.0)
    policy = DelayedPolicy(inner, 0.3)  # longer than two policy ticks
    res, model = run_realtime_on_spring_model(policy, layout, duration_s=3.0)
    assert res.reason == "duration", res.error
    assert res.chunks >= 2
    assert res.ticks_waiting_on_inference == 0
    assert res.actions_dropped > 0  # the first rows of every chunk were already past
    dt = 1.0 / 7.0
    assert all(-dt / 2 <= late < dt / 2 for _, _, late in res.executed)
    assert all(idx >= 2 for _, idx, _ in res.executed)  # 0.3 s latency: rows 0..2 are past
    # the gripper loop kept stepping on tactile frames while inference was busy (timing bounds are loose:
    # the benchmark measures jitter, this test runs on shared CPUs)
    assert res.control_steps >= 0.5 * 25 * 3.0
    assert np.median(res.control_periods_s) == pytest.approx(0.04, abs=0.01)
    assert model.gripper.contact_force_n() == pytest.approx(-3.0, abs=0.5)


def test_safety_threshold_ends_the_rollout() -> None:
    goal = start_pose()
    goal[:3, 3] = (0.5, 0.0, 0.1)  # moving down into a "table" at z = 0.2

    def table(T: np.ndarray) -> np.ndarray:
        depth = max(0.0, 0.2 - float(T[2, 3]))
        return np.array([0.0, 0.0, 5000.0 * depth, 0.0, 0.0, 0.0])

    layout = ActionLayout.for_variant("vision-only")
    policy = GoToPolicy(layout, goal, speed_m_s=0.1, closed=1.0)
    rig, model = build_spring_rig(T_base_ee0=start_pose(), wrench_fn=table, arm_max_linear_speed_m_s=0.1)
    rig.connect()
    safety = SafetyLimits(SafetyConfig(max_force_n=30.0))
    runner = PolicyRunner(rig, policy, layout, VariantObservationBuilder("vision-only"), safety=safety)
    res = runner.run_stepped(model.advance, duration_s=10.0)
    assert res.reason == "safety"
    assert res.error is not None and "force" in res.error
    z = model.arm.current_pose()[2, 3]
    assert 0.19 <= z < 0.2  # stopped within a tactile frame (4 mm at 0.1 m/s) of exceeding 30 N (6 mm)
    assert runner.controller.mode == GripperMode.BINARY


def test_done_callback_and_bad_chunks() -> None:
    layout = ActionLayout.for_variant("tactile-aware")
    policy = GoToPolicy(layout, start_pose())
    _, model, runner = _runner(policy, RunnerConfig(), "tactile-aware")
    runner.done = lambda snap: snap.t_ns >= 1_000_000_000
    res = runner.run_stepped(model.advance, duration_s=5.0)
    assert res.reason == "done" and res.duration_s == pytest.approx(1.0, abs=0.2)

    class WrongShape:
        def predict_chunk(self, obs: dict[str, np.ndarray]) -> np.ndarray:
            assert obs[STATE].shape == (2, 10)
            return np.zeros((16, len(ACTION_NAMES["farm"])))

    _, plant2, runner2 = _runner(WrongShape(), RunnerConfig(), "tactile-aware")
    res2 = runner2.run_stepped(plant2.advance, duration_s=1.0)
    assert res2.reason == "error" and res2.error is not None and "(n_actions, 10)" in res2.error


def test_runner_needs_arm_gripper_tactile() -> None:
    rig, _ = build_spring_rig(SpringGripperParams())
    rig.arm = None
    with pytest.raises(ConfigurationError):
        PolicyRunner(
            rig,
            GoToPolicy(ActionLayout.for_variant("farm"), np.eye(4)),
            ActionLayout.for_variant("farm"),
            VariantObservationBuilder("vision-only"),
        )
    with pytest.raises(DataError):
        ActionLayout.for_variant("farm").decode(np.zeros(5))
