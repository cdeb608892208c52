"""Width <-> ticks least squares, its refusal of bad data, and the guided sweep on the real driver + emulator."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np
import pytest

from farm_core.calibration.aruco_width import (
    ArucoWidthConfig,
    ArucoWidthMeter,
    CameraIntrinsics,
    MarkersNotVisibleError,
)
from farm_core.calibration.flows import WidthCalibrationFlow, load_calibration
from farm_core.calibration.width_fit import SweepConfig, WidthFitConfig, fit_width_map
from farm_core.devices.dynamixel import DynamixelGripper
from farm_core.devices.emulators.dynamixel_pty import XL430Emulator
from farm_core.errors import CalibrationError

TRUE_TICKS_AT_ZERO = 3310.0
TRUE_TICKS_PER_M = -31_500.0


def test_fit_recovers_a_known_map_from_noisy_samples() -> None:
    rng = np.random.default_rng(1)
    w = np.linspace(0.085, 0.005, 15)
    ticks = np.round(TRUE_TICKS_AT_ZERO + TRUE_TICKS_PER_M * w)
    measured = w + rng.normal(0, 0.0003, w.size)
    res = fit_width_map(ticks, measured)
    assert res.width_map.ticks_per_m == pytest.approx(TRUE_TICKS_PER_M, rel=0.01)
    assert res.width_map.ticks_at_zero == pytest.approx(TRUE_TICKS_AT_ZERO, abs=15)
    assert res.rms_residual_m < 0.0006 and res.r_squared > 0.999
    assert res.n_samples == 15 and res.span_m == pytest.approx(0.08, abs=0.002)


@pytest.mark.parametrize(
    ("ticks", "widths", "match"),
    [
        ([100, 200, 300], [0.08, 0.05, 0.02], "only 3 usable samples"),
        (np.linspace(700, 720, 8), np.linspace(0.050, 0.052, 8), "span only"),
        (np.full(8, 900.0), np.linspace(0.08, 0.0, 8), "implausible"),
        (np.linspace(700, 3300, 8), np.linspace(0.08, 0.0, 8) + np.array([0, 0, 0.01, 0, 0, 0, 0, 0]), "residuals"),
        ([1, 2, np.nan, 4, 5, 6], [0.08, 0.07, 0.06, np.nan, 0.04, 0.03], "usable samples"),
    ],
)
def test_fit_refuses_data_that_cannot_determine_the_map(ticks: object, widths: object, match: str) -> None:
    with pytest.raises(CalibrationError, match=match):
        fit_width_map(ticks, widths)  # type: ignore[arg-type]


# -- the guided sweep: real driver on the emulator, widths measured by ArUco on rendered wrist images ------

INTR = CameraIntrinsics(fx=600.0, fy=600.0, cx=424.0, cy=240.0)
MARKER_M = 0.012
OFFSET_M = 0.02  # marker centre distance when the fingers touch
DEPTH_M = 0.18


def render_fingers(width_m: float) -> np.ndarray:
    """An 848x480 RGB wrist image with markers 0 and 1 fronto-parallel at the finger positions for width_m."""
    img = np.full((480, 848, 3), 200, np.uint8)
    dictionary = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50)
    side_px = round(INTR.fx * MARKER_M / DEPTH_M)
    half_sep = (width_m + OFFSET_M) / 2
    for marker_id, x_m in ((0, -half_sep), (1, half_sep)):
        tile = cv2.aruco.generateImageMarker(dictionary, marker_id, side_px)
        u = INTR.cx + INTR.fx * x_m / DEPTH_M
        v = INTR.cy
        u0, v0 = round(u - side_px / 2), round(v - side_px / 2)
        img[v0 - 6 : v0 + side_px + 6, u0 - 6 : u0 + side_px + 6] = 255
        img[v0 : v0 + side_px, u0 : u0 + side_px] = tile[:, :, None]
    return img


def camera_on(emulator: XL430Emulator) -> Callable[[], float | None]:
    """The 'camera': the true finger gap follows the emulated motor through the true (unknown) map."""
    meter = ArucoWidthMeter(ArucoWidthConfig(INTR, MARKER_M, width_offset_m=OFFSET_M))

    def measure() -> float | None:
        true_w = (emulator.position() - TRUE_TICKS_AT_ZERO) / TRUE_TICKS_PER_M
        return meter.measure(render_fingers(true_w)).width_m

    return measure


def test_rendered_markers_measure_the_true_width() -> None:
    meter = ArucoWidthMeter(ArucoWidthConfig(INTR, MARKER_M, width_offset_m=OFFSET_M))
    for w in (0.0, 0.03, 0.08):
        assert meter.measure(render_fingers(w)).width_m == pytest.approx(w, abs=0.0015)


def test_width_flow_sweeps_fits_saves_and_the_rig_loads_it(tmp_path: Path) -> None:
    with (
        XL430Emulator(initial_position=700) as emu,
        DynamixelGripper.from_settings("g", {"port": emu.port, "latency_timer_ms": 100}) as g,
    ):
        flow = WidthCalibrationFlow(
            g, camera_on(emu), tmp_path, sweep=SweepConfig(open_ticks=700, closed_ticks=3250, steps=8, settle_s=0.45)
        )
        step = flow.start()
        assert step.state == "running" and step.total == 8 and "markers 0 and 1" in step.instruction
        while flow.state == "running":
            step = flow.capture()
            assert step.last_sample is not None and step.last_sample["width_m"] is not None
        assert step.state == "ready" and step.samples == 8
        record = flow.finish()
        assert flow.state == "finished"
        wm = g.width_map
        assert wm.ticks_per_m == pytest.approx(TRUE_TICKS_PER_M, rel=0.03)
        assert wm.width_m(2000) == pytest.approx((2000 - TRUE_TICKS_AT_ZERO) / TRUE_TICKS_PER_M, abs=0.0015)
    assert record.path == tmp_path / "width.json"
    saved = load_calibration("width", tmp_path)
    assert saved["result"]["width_map"]["ticks_per_m"] == pytest.approx(wm.ticks_per_m)
    assert len(list(tmp_path.glob("width-*.json"))) == 1  # the timestamped history copy
    loaded = DynamixelGripper.from_settings("g2", {"width_calibration": str(record.path)})
    assert loaded.width_map.ticks_per_m == pytest.approx(wm.ticks_per_m)
    assert json.loads(record.path.read_text())["kind"] == "width"


def test_width_flow_uses_the_stopped_motor_position_when_blocked(tmp_path: Path) -> None:
    with (
        XL430Emulator(initial_position=700) as emu,
        DynamixelGripper.from_settings("g", {"port": emu.port, "latency_timer_ms": 100}) as g,
    ):
        emu.set_obstacle(2200.0)  # an object stops the fingers: the motor stops with them
        sweep = SweepConfig(open_ticks=700, closed_ticks=3250, steps=6, settle_s=0.35)
        flow = WidthCalibrationFlow(g, camera_on(emu), tmp_path, sweep=sweep, fit=WidthFitConfig(min_samples=4))
        flow.run()
        assert flow.state == "finished"
        assert max(s["present_ticks"] for s in flow.samples) < 2200 + 260  # squeezed in by at most stall/stiffness
        assert g.width_map.width_m(1400) == pytest.approx((1400 - TRUE_TICKS_AT_ZERO) / TRUE_TICKS_PER_M, abs=0.002)


def test_width_flow_refuses_to_finish_without_visible_markers(tmp_path: Path) -> None:
    meter = ArucoWidthMeter(ArucoWidthConfig(INTR, MARKER_M, width_offset_m=OFFSET_M))

    def hidden() -> float | None:
        try:
            return meter.measure(np.full((480, 848, 3), 200, np.uint8)).width_m
        except MarkersNotVisibleError:
            return None

    with (
        XL430Emulator(initial_position=700) as emu,
        DynamixelGripper.from_settings("g", {"port": emu.port, "latency_timer_ms": 100}) as g,
    ):
        sweep = SweepConfig(open_ticks=700, closed_ticks=3250, steps=6, settle_s=0.05)
        flow = WidthCalibrationFlow(g, hidden, tmp_path, sweep=sweep)
        flow.start()
        for _ in range(6):
            flow.capture()
        with pytest.raises(CalibrationError, match="markers visible"):
            flow.finish()
        assert flow.state == "ready" and not (tmp_path / "width.json").exists()
    with pytest.raises(CalibrationError, match="not running"):
        flow.capture()


def test_settings_without_the_file_fail_with_advice(tmp_path: Path) -> None:
    with pytest.raises(CalibrationError, match="farm calibrate width"):
        DynamixelGripper.from_settings("g", {"width_calibration": str(tmp_path / "width.json")})
