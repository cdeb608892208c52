"""The safety pieces of a hardware rollout: the rig file's tables, the guard's stale-sensor and fault
checks, the squeeze cap and the logged clamps, on the analytic spring model rig (real device interfaces)."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from farm_core.control.deployment_settings import parse_deployment, parse_safety, safety_summary
from farm_core.control.observation import RigSnapshot
from farm_core.control.rig_rollout import failure_code
from farm_core.control.rig_safety import LoggedSafetyLimits, RolloutGuard, SqueezeCappedController, StaleSensorError
from farm_core.control.runner_config import RunResult
from farm_core.control.spring_model import build_spring_rig
from farm_core.errors import ConfigurationError
from farm_core.rig import load_rig_config
from tests.control.spring_runs import start_pose


def test_the_rig_files_tables_parse_and_bad_fields_are_named() -> None:
    cfg = load_rig_config("emulated")
    safety = parse_safety(cfg.safety)
    assert safety.max_sensor_age_s == 0.2 and safety.limits().max_linear_speed_m_s == 0.1
    summary = safety_summary(
        safety, parse_deployment(cfg.deployment), {k: d.settings() for k, d in cfg.devices.items()}
    )
    assert summary["gripper_pwm_limit"] == 600 and summary["arm_force_limit_n"] == 25.0
    with pytest.raises(ConfigurationError, match=r"safety\.max_sensor_age_s"):
        parse_safety({"max_sensor_age_s": -1})
    with pytest.raises(ConfigurationError, match="workspace_max_m must exceed"):
        parse_safety({"workspace_min_m": [0.5, 0, 0], "workspace_max_m": [0.4, 1, 1]})
    with pytest.raises(ConfigurationError, match=r"deployment\.start_pose"):
        parse_deployment({"start_pose": [0, 0, 0]})
    T = parse_deployment({"start_position_m": [0.4, 0.1, 0.3]}).start_pose(start_pose())
    assert np.allclose(T[:3, 3], (0.4, 0.1, 0.3)) and np.allclose(T[:3, :3], np.eye(3))


def test_the_guard_ends_a_rollout_on_a_stale_tactile_frame_and_on_the_operators_word() -> None:
    rig, model = build_spring_rig(realtime=True, T_base_ee0=start_pose())
    rig.connect()
    model.start_realtime()
    try:
        end, stop = threading.Event(), threading.Event()
        guard = RolloutGuard(rig, 0.2, end, stop)
        snap = RigSnapshot(t_ns=0, T_policy_body=np.eye(4))
        time.sleep(0.2)
        assert guard(snap) is False  # frames are fresh
        model.stop()  # the sensors stop delivering
        time.sleep(0.3)
        with pytest.raises(StaleSensorError, match=r"tactile .* stopped delivering"):
            guard(snap)
        assert guard.fault is not None and guard.fault[0] == "stale_tactile"
        code, reason = failure_code(RunResult(reason="safety", error=str(guard.fault[1])), guard)
        assert code == "stale_tactile" and "ms old" in reason
        fresh = RolloutGuard(rig, 10.0, end, stop)
        end.set()
        assert fresh(snap) is True and fresh.ended_by == "operator"
        assert failure_code(RunResult(reason="done"), fresh) == (None, "ended by the operator")
        assert failure_code(RunResult(reason="duration"), RolloutGuard(rig, 1, end, stop))[0] == "timeout"
    finally:
        model.stop()
        rig.disconnect()


def test_targets_are_clamped_and_reported_and_the_squeeze_is_capped() -> None:
    seen: list[tuple[np.ndarray, np.ndarray, bool]] = []
    limits = LoggedSafetyLimits(
        parse_safety({}).limits(), on_target=lambda a, b, r: seen.append((a, b, r.workspace_clamped))
    )
    T = start_pose()
    T[:3, 3] = (2.0, 0.0, 0.3)  # far outside the box
    T_safe, report = limits.clamp_target(T, start_pose(), 0.1)
    assert report.workspace_clamped and report.linear_speed_clamped and limits.clamps == 1
    assert np.linalg.norm(T_safe[:3, 3] - start_pose()[:3, 3]) == pytest.approx(0.025)
    assert seen and seen[0][0][0, 3] == 2.0 and seen[0][2] is True
    rig, _ = build_spring_rig()
    rig.connect()
    try:
        assert rig.gripper is not None
        controller = SqueezeCappedController(rig.gripper, scheme="dual")
        controller.max_squeeze_n = 5.0
        controller.set_target(0.02, -12.0)
        assert controller.capped == 1 and controller._targets.force_n == -5.0
        controller.set_target(0.02, -3.0)
        assert controller.capped == 1 and controller._targets.force_n == -3.0
    finally:
        rig.disconnect()
