"""The dual-mode gripper controller on the analytic spring model (farm_core.control.spring_model)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from farm_core.control.dual_mode import DualModeConfig, DualModeController, GripperMode
from farm_core.control.pid import PID, PIDConfig
from farm_core.control.spring_model import SpringGripperParams, build_spring_rig
from farm_core.errors import ConfigurationError


def _rig(params: SpringGripperParams | None = None):  # type: ignore[no-untyped-def]
    rig, model = build_spring_rig(params)
    rig.connect()
    return rig, model


def test_switches_exactly_at_threshold_on_target_force() -> None:
    rig, _ = _rig()
    c = DualModeController(rig.gripper, DualModeConfig(filter_window=1))
    thr = c.config.contact_threshold_n
    assert thr == -0.5
    c.set_target(0.03, thr)  # exactly at the threshold: not below -> width control
    assert c.step(-5.0).mode == GripperMode.WIDTH
    c.set_target(0.03, np.nextafter(thr, -1.0))  # the next float below: force control
    assert c.step(-5.0).mode == GripperMode.FORCE
    c.set_target(0.03, thr)  # and back
    st_ = c.step(-5.0)
    assert st_.mode == GripperMode.WIDTH
    assert st_.goal_width_m == pytest.approx(0.03)


def test_switches_exactly_at_threshold_on_estimated_force_both_directions() -> None:
    rig, _ = _rig()
    c = DualModeController(rig.gripper, DualModeConfig(filter_window=1))
    c.set_target(0.03, -5.0)
    below = float(np.nextafter(-0.5, -1.0))
    modes = [c.step(f).mode for f in (-0.2, -0.5, below, -3.0, below, -0.5, -0.1, below)]
    assert modes == [
        GripperMode.WIDTH,
        GripperMode.WIDTH,
        GripperMode.FORCE,
        GripperMode.FORCE,
        GripperMode.FORCE,
        GripperMode.WIDTH,
        GripperMode.WIDTH,
        GripperMode.FORCE,
    ]


def test_switch_uses_the_moving_average() -> None:
    rig, _ = _rig()
    c = DualModeController(rig.gripper, DualModeConfig(filter_window=4))
    c.set_target(0.03, -5.0)
    # (values exact in binary) a single strong frame does not switch: mean of 0, 0, 0, -1 is -0.25
    for f in (0.0, 0.0, 0.0, -1.0):
        s = c.step(f)
    assert s.mode == GripperMode.WIDTH and s.force_filtered_n == -0.25
    c.reset()
    c.set_target(0.03, -5.0)
    seq = [
        (-0.25, -0.25, GripperMode.WIDTH),
        (-0.75, -0.5, GripperMode.WIDTH),  # exactly at the threshold
        (-0.75, -0.75 * 2 / 3 - 0.25 / 3, GripperMode.FORCE),
        (-0.25, -0.5, GripperMode.WIDTH),  # back to exactly the threshold: width
        (-1.0, -0.6875, GripperMode.FORCE),
        (0.0, -0.5, GripperMode.WIDTH),
    ]
    for f, mean, want in seq:
        s = c.step(f)
        assert s.force_filtered_n == pytest.approx(mean, abs=1e-15)
        assert s.mode == want, (f, s.force_filtered_n)


def test_width_mode_sends_target_width_through_the_width_map() -> None:
    rig, _ = _rig()
    g = rig.gripper
    c = DualModeController(g)
    c.set_target(0.037, -0.2)  # target force above the threshold: width control
    s = c.step(-4.0)
    assert s.mode == GripperMode.WIDTH
    assert s.goal_ticks == g.width_map.ticks(0.037)
    assert g.read_latest(1.0) is not None
    assert rig.gripper.goal_width_m == pytest.approx(g.width_map.width_m(g.width_map.ticks(0.037)))


def test_width_only_scheme_never_uses_force() -> None:
    rig, _ = _rig()
    c = DualModeController(rig.gripper, scheme="width")
    c.set_target(0.02, -8.0)
    for _ in range(5):
        s = c.step(-6.0)
        assert s.mode == GripperMode.WIDTH
        assert s.goal_width_m == pytest.approx(0.02)


def test_binary_scheme_fully_open_or_closed() -> None:
    rig, _ = _rig()
    g = rig.gripper
    c = DualModeController(g, scheme="binary")
    c.set_binary_target(0.9)
    s = c.step(-10.0)
    assert s.mode == GripperMode.BINARY and s.goal_ticks == g.width_map.ticks(g.width_map.min_width_m)
    c.set_binary_target(0.1)
    s = c.step(-10.0)
    assert s.goal_ticks == g.width_map.ticks(g.width_map.max_width_m)
    c.set_binary_target(True)
    assert c.step(0.0).goal_width_m == g.width_map.min_width_m


@pytest.mark.parametrize("width_base", ["measured", "commanded"])
def test_sign_convention_too_much_squeeze_opens_too_little_closes(width_base: str) -> None:
    rig, model = _rig(SpringGripperParams(object_width_m=0.04))
    g = rig.gripper
    cfg = DualModeConfig(filter_window=1, bumpless_transfer=False, width_base=width_base)  # type: ignore[arg-type]
    # hold the object in width mode first so there is a present width and a previous goal
    c = DualModeController(g, cfg)
    c.set_target(0.035, -0.1)
    c.step(0.0)
    model.advance(0.2)
    base = g.width() if width_base == "measured" else c.status().goal_width_m
    assert base is not None
    c.set_target(0.035, -5.0)
    s = c.step(-9.0)  # pressing harder than the target: e = -9 - (-5) < 0
    assert s.mode == GripperMode.FORCE and s.error_n < 0
    assert s.width_increment_m > 0 and s.goal_width_m is not None and s.goal_width_m > base  # opens
    c2 = DualModeController(g, cfg)
    c2.set_target(0.035, -0.1)
    c2.step(0.0)
    base2 = g.width() if width_base == "measured" else c2.status().goal_width_m
    assert base2 is not None
    c2.set_target(0.035, -5.0)
    s2 = c2.step(-1.0)  # pressing less than the target: e = -1 - (-5) > 0
    assert s2.error_n > 0
    assert s2.width_increment_m < 0 and s2.goal_width_m is not None and s2.goal_width_m < base2  # closes


@pytest.mark.parametrize("stiffness", [800.0, 3000.0, 20000.0])
@pytest.mark.parametrize("target_n", [-2.0, -6.0])
def test_closed_loop_converges_to_target_force(stiffness: float, target_n: float) -> None:
    rig, model = _rig(SpringGripperParams(object_width_m=0.04, object_stiffness_n_per_m=stiffness))
    c = DualModeController(rig.gripper)
    c.set_target(0.03, target_n)  # width target inside the object: contact is reached in width mode
    forces = []
    for _ in range(150):  # 6 s at 25 Hz
        model.advance(0.04)
        frame = rig.tactile.read_latest(1.0)
        assert frame.grid_gt_n is not None
        f = float(frame.grid_gt_n[2].sum())
        forces.append(f)
        c.step(f, dt_s=0.04, t_ns=frame.t_ns)
    assert c.mode == GripperMode.FORCE
    tail = np.asarray(forces[-25:])
    # tick quantisation of the motor limits the resolution to ~stiffness * 50 um / 2
    tol = max(0.1, 0.5 * stiffness * 5e-5)
    assert abs(tail.mean() - target_n) < tol, (tail.mean(), target_n)
    assert np.all(np.abs(tail - target_n) < 3 * tol)


def test_force_loop_follows_a_changing_target() -> None:
    rig, model = _rig(SpringGripperParams(object_width_m=0.03, object_stiffness_n_per_m=2500.0))
    c = DualModeController(rig.gripper)
    for target in (-3.0, -8.0, -1.5):
        c.set_target(0.02, target)
        for _ in range(75):
            model.advance(0.04)
            frame = rig.tactile.read_latest(1.0)
            assert frame.grid_gt_n is not None
            c.step(float(frame.grid_gt_n[2].sum()), dt_s=0.04)
        assert rig.gripper.contact_force_n() == pytest.approx(target, abs=0.15)


@settings(max_examples=60, deadline=None)
@given(
    errors=st.lists(st.floats(min_value=-80.0, max_value=80.0, allow_nan=False), min_size=1, max_size=200),
    ki=st.floats(min_value=1e-4, max_value=1.0),
    limit=st.floats(min_value=1e-4, max_value=0.05),
)
def test_pid_integral_never_leaves_its_bounds(errors: list[float], ki: float, limit: float) -> None:
    pid = PID(PIDConfig(kp=1e-4, ki=ki, kd=1e-5, output_min=-limit, output_max=limit))
    lo, hi = pid.config.integral_bounds
    for e in errors:
        u = pid.update(e, 0.04)
        assert lo <= pid.integral <= hi
        assert -limit - 1e-15 <= ki * pid.integral <= limit + 1e-15
        assert -limit <= u <= limit


def test_pid_unwinds_immediately_after_saturation() -> None:
    """With the clamp, a long saturation does not delay the reaction to an error of the other sign."""
    pid = PID(PIDConfig(kp=0.0, ki=1.0, kd=0.0, output_min=-1.0, output_max=1.0))
    for _ in range(1000):
        pid.update(10.0, 0.04)
    assert pid.integral == pytest.approx(1.0)
    pid.update(-10.0, 0.04)  # one step of the opposite error already moves the output off the limit
    assert pid.last.output == pytest.approx(1.0 - 0.4)


def test_controller_integral_stays_bounded_under_an_unreachable_target() -> None:
    """An object too soft for the target: the loop saturates, the integral stays clamped."""
    rig, model = _rig(SpringGripperParams(object_width_m=0.04, object_stiffness_n_per_m=100.0))
    c = DualModeController(rig.gripper)
    c.set_target(0.0, -20.0)
    lo, hi = c.pid.config.integral_bounds
    for _ in range(200):
        model.advance(0.04)
        frame = rig.tactile.read_latest(1.0)
        assert frame.grid_gt_n is not None
        s = c.step(float(frame.grid_gt_n[2].sum()))
        assert lo <= c.pid.integral <= hi
        assert abs(s.width_increment_m) <= c.config.max_width_increment_m + 1e-12


def test_invalid_configs_are_rejected() -> None:
    with pytest.raises(ConfigurationError):
        DualModeConfig(contact_threshold_n=0.5)
    with pytest.raises(ConfigurationError):
        DualModeConfig(filter_window=0)
    with pytest.raises(ConfigurationError):
        PIDConfig(kp=-1.0, ki=0.0, kd=0.0, output_min=-1.0, output_max=1.0)
    rig, _ = _rig()
    with pytest.raises(ConfigurationError):
        DualModeController(rig.gripper, scheme="torque")  # type: ignore[arg-type]
