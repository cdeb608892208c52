"""Guided calibration flows that a person (CLI) or the API drives step by step.

Every flow has the same life cycle: ``start()`` -> repeated ``capture()`` (each returns the next
:class:`FlowStep` with the instruction to show) -> ``finish()``, which fits, saves the result as JSON under
the calibration directory (``<dir>/<kind>.json`` plus a timestamped copy) and applies it where the flow
can (the width map goes onto the gripper). ``cancel()`` abandons a flow. A failing capture raises and
leaves the flow at the same step so the person can fix the cause and capture again. The saved files are
what the rig loads: ``width.json`` through the DYNAMIXEL driver's ``width_calibration`` setting,
``hand_eye.json`` through :func:`farm_core.calibration.hand_eye.load_hand_eye`.

Flows:

- ``width``: a slow closing sweep of the gripper; at each step the wrist camera measures the finger gap
  (ArUco markers 0 and 1) -> :class:`WidthMap` (:mod:`farm_core.calibration.width_fit`).
- ``hand-eye``: the person moves the arm through varied poses; each capture pairs the arm's EE pose with
  the OptiTrack body pose -> tracker frame in the robot base (:mod:`farm_core.calibration.hand_eye`).
- ``tactile-reference``: the tactile sensor with nothing touching; one capture combines a second of frames
  into the sensor's marker-dot reference (``tactile_reference.png``, which a GelSight Mini's
  ``marker_reference`` setting loads) for the estimator's marker shear (:mod:`farm_core.force.marker_reference`).
"""

from __future__ import annotations

import datetime as _dt
import json
import logging
import time
from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

import numpy as np

from farm_core.calibration.aruco_width import (
    ArucoWidthConfig,
    ArucoWidthMeter,
    CameraIntrinsics,
    MarkersNotVisibleError,
)
from farm_core.calibration.hand_eye import HandEyeConfig, HandEyeResult, calibrate_hand_eye
from farm_core.calibration.width_fit import SweepConfig, WidthFitConfig, fit_width_map, sweep_goals
from farm_core.devices.interfaces import Arm, Camera, Gripper, PoseTracker, TactileSensor
from farm_core.errors import CalibrationError, ConfigurationError

if TYPE_CHECKING:
    from farm_core.force.marker_reference import MarkerReference

log = logging.getLogger(__name__)

FlowState = Literal["created", "running", "ready", "finished", "cancelled"]
CALIBRATION_FILES = {
    "width": "width.json",
    "hand-eye": "hand_eye.json",
    "tactile-reference": "tactile_reference.json",
}
#: the image a tactile-reference calibration writes next to its record
TACTILE_REFERENCE_PNG = "tactile_reference.png"


@dataclass(frozen=True)
class FlowStep:
    """What to show the person: step ``index`` (0-based) of ``total``, the instruction, progress."""

    kind: str
    state: FlowState
    index: int
    total: int
    instruction: str
    samples: int
    last_sample: dict[str, Any] | None = None

    def to_json(self) -> dict[str, Any]:
        return asdict(self)


@dataclass(frozen=True)
class CalibrationRecord:
    """A finished calibration: where it was saved and what it found."""

    kind: str
    path: Path
    created_at: str
    result: dict[str, Any]
    samples: list[dict[str, Any]] = field(default_factory=list)

    def to_json(self) -> dict[str, Any]:
        return {
            "kind": self.kind,
            "path": str(self.path),
            "created_at": self.created_at,
            "result": self.result,
            "samples": self.samples,
        }


def calibration_path(kind: str, calibration_dir: str | Path) -> Path:
    """``<calibration_dir>/<file>`` for a flow kind (a key of :data:`CALIBRATION_FILES`)."""
    if kind not in CALIBRATION_FILES:
        raise ConfigurationError(f"unknown calibration '{kind}' (known: {', '.join(CALIBRATION_FILES)})")
    return Path(calibration_dir) / CALIBRATION_FILES[kind]


def save_calibration(
    kind: str, result: dict[str, Any], calibration_dir: str | Path, samples: list[dict[str, Any]] | None = None
) -> CalibrationRecord:
    """Write ``<dir>/<kind file>`` (the current calibration) and a timestamped copy; return the record."""
    path = calibration_path(kind, calibration_dir)
    path.parent.mkdir(parents=True, exist_ok=True)
    now = _dt.datetime.now(_dt.UTC)
    record = CalibrationRecord(kind, path, now.isoformat(timespec="seconds"), result, samples or [])
    text = json.dumps(record.to_json(), indent=2)
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(text)
    tmp.replace(path)
    (path.parent / f"{path.stem}-{now.strftime('%Y%m%dT%H%M%SZ')}.json").write_text(text)
    return record


def load_calibration(kind: str, calibration_dir: str | Path) -> dict[str, Any]:
    """The saved record of ``kind`` as a dict; raises CalibrationError when there is none."""
    path = calibration_path(kind, calibration_dir)
    if not path.is_file():
        raise CalibrationError(f"no {kind} calibration at '{path}': run 'farm calibrate {kind}'")
    try:
        data: dict[str, Any] = json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise CalibrationError(f"{kind} calibration '{path}' is corrupt ({err}): run it again") from err
    return data


class CalibrationFlow(ABC):
    """Base of the guided flows (see the module docstring for the life cycle)."""

    kind = "calibration"

    def __init__(self, calibration_dir: str | Path, total_steps: int) -> None:
        self.calibration_dir = Path(calibration_dir)
        self.total_steps = total_steps
        self.state: FlowState = "created"
        self.index = 0
        self.samples: list[dict[str, Any]] = []
        self.record: CalibrationRecord | None = None

    # -- to implement ----------------------------------------------------------------------------------
    @abstractmethod
    def _instruction(self) -> str: ...

    @abstractmethod
    def _on_start(self) -> None: ...

    @abstractmethod
    def _capture(self) -> dict[str, Any]:
        """Take one sample (raise to stay at this step); returns its JSON-able description."""

    @abstractmethod
    def _solve(self) -> dict[str, Any]:
        """Fit and apply the result; returns it as JSON."""

    # -- life cycle ------------------------------------------------------------------------------------
    def step(self) -> FlowStep:
        """The current step."""
        if self.state == "ready":
            text = f"All {self.total_steps} samples captured: finish() to fit and save."
        elif self.state == "finished":
            text = f"Saved to {self.record.path if self.record else '?'}."
        elif self.state == "cancelled":
            text = "Cancelled."
        elif self.state == "created":
            text = "start() to begin."
        else:
            text = self._instruction()
        last = self.samples[-1] if self.samples else None
        return FlowStep(self.kind, self.state, self.index, self.total_steps, text, len(self.samples), last)

    def start(self) -> FlowStep:
        if self.state != "created":
            raise CalibrationError(f"{self.kind} calibration already {self.state}: make a new flow")
        self._on_start()
        self.state = "running"
        return self.step()

    def capture(self) -> FlowStep:
        """Take the sample of the current step and move on."""
        if self.state != "running":
            raise CalibrationError(f"{self.kind} calibration is {self.state}, not running: cannot capture")
        sample = self._capture()
        self.samples.append(sample)
        self.index += 1
        if self.index >= self.total_steps:
            self.state = "ready"
        return self.step()

    def finish(self) -> CalibrationRecord:
        """Fit, apply and save; raises CalibrationError (the flow stays ready) when the data do not fit."""
        if self.state not in ("ready", "running"):
            raise CalibrationError(f"{self.kind} calibration is {self.state}: nothing to finish")
        result = self._solve()
        self.record = save_calibration(self.kind, result, self.calibration_dir, self.samples)
        self.state = "finished"
        return self.record

    def cancel(self) -> None:
        self.state = "cancelled"

    def run(self, on_step: Callable[[FlowStep], None] | None = None) -> CalibrationRecord:
        """Run every step without pauses (for automated setups); ``on_step`` sees each step."""
        step = self.start()
        while self.state == "running":
            if on_step is not None:
                on_step(step)
            step = self.capture()
        return self.finish()


def aruco_width_source(
    camera: Camera, config: ArucoWidthConfig, frames: int = 3, timeout_s: float = 1.0
) -> Callable[[], float | None]:
    """A width measurement from ``camera`` frames: the median over ``frames`` frames in which both markers
    are visible, or None when none of them shows both."""
    meter = ArucoWidthMeter(config)

    def measure() -> float | None:
        widths = []
        for _ in range(frames):
            frame = camera.read(timeout_s=timeout_s)
            try:
                widths.append(meter.measure(frame.image).width_m)
            except MarkersNotVisibleError as err:
                log.info("width sample skipped: %s", err)
        return float(np.median(widths)) if widths else None

    return measure


class WidthCalibrationFlow(CalibrationFlow):
    """The closing sweep: each capture moves the gripper one step closer and measures the gap."""

    kind = "width"

    def __init__(
        self,
        gripper: Gripper,
        measure_width_m: Callable[[], float | None],
        calibration_dir: str | Path,
        sweep: SweepConfig | None = None,
        fit: WidthFitConfig | None = None,
    ) -> None:
        wm = gripper.width_map
        self.sweep = sweep or SweepConfig(open_ticks=wm.ticks(wm.max_width_m), closed_ticks=wm.ticks(wm.min_width_m))
        super().__init__(calibration_dir, self.sweep.steps)
        self.gripper = gripper
        self.measure_width_m = measure_width_m
        self.fit = fit or WidthFitConfig(max_width_m=wm.max_width_m)
        self.goals = sweep_goals(self.sweep)
        self.result: Any = None

    def _instruction(self) -> str:
        if self.index == 0:
            return (
                "Remove everything from between the fingers and keep ArUco markers 0 and 1 in the wrist camera's "
                f"view. Each capture closes the gripper one step ({self.total_steps} steps, slowly)."
            )
        return f"Step {self.index + 1}/{self.total_steps}: capture to close further."

    def _on_start(self) -> None:
        self.gripper.set_torque(True)
        self.gripper.set_goal_position(self.goals[0])
        time.sleep(self.sweep.settle_s)

    def _capture(self) -> dict[str, Any]:
        goal = self.goals[self.index]
        self.gripper.set_goal_position(goal)
        time.sleep(self.sweep.settle_s)
        present = self.gripper.present_position()
        width = self.measure_width_m()
        return {"goal_ticks": goal, "present_ticks": present, "width_m": width}

    def _solve(self) -> dict[str, Any]:
        usable = [s for s in self.samples if s["width_m"] is not None]
        result = fit_width_map([s["present_ticks"] for s in usable], [s["width_m"] for s in usable], self.fit)
        self.result = result
        self.gripper.width_map = result.width_map
        self.gripper.set_goal_position(self.goals[0])  # open again
        return result.to_json()


class HandEyeCalibrationFlow(CalibrationFlow):
    """Pairs arm EE poses with OptiTrack body poses at ``n_poses`` rest poses chosen by the person."""

    kind = "hand-eye"

    def __init__(
        self,
        arm: Arm,
        pose_tracker: PoseTracker,
        calibration_dir: str | Path,
        n_poses: int = 10,
        config: HandEyeConfig | None = None,
        tracker_timeout_s: float = 1.0,
    ) -> None:
        super().__init__(calibration_dir, n_poses)
        self.arm = arm
        self.pose_tracker = pose_tracker
        self.config = config or HandEyeConfig()
        self.tracker_timeout_s = tracker_timeout_s
        self.result: HandEyeResult | None = None

    def _instruction(self) -> str:
        return (
            f"Pose {self.index + 1}/{self.total_steps}: move the arm to a new rest pose (change the orientation "
            "by 20-40 deg about different axes, keep the rigid body visible to the cameras), then capture."
        )

    def _on_start(self) -> None:
        self.pose_tracker.read(timeout_s=self.tracker_timeout_s)

    def _capture(self) -> dict[str, Any]:
        T_base_ee = self.arm.current_pose()
        sample = self.pose_tracker.read(timeout_s=self.tracker_timeout_s)
        if not sample.tracked:
            raise CalibrationError("hand-eye: the rigid body is not tracked now: make it visible and capture again")
        T_tracker_body = np.eye(4)
        T_tracker_body[:3, :3] = sample.rotation
        T_tracker_body[:3, 3] = sample.position_m
        return {"T_base_ee": T_base_ee.tolist(), "T_tracker_body": T_tracker_body.tolist()}

    def _solve(self) -> dict[str, Any]:
        A = [np.array(s["T_base_ee"]) for s in self.samples]
        B = [np.array(s["T_tracker_body"]) for s in self.samples]
        self.result = calibrate_hand_eye(A, B, self.config)
        return self.result.to_json()


class TactileReferenceFlow(CalibrationFlow):
    """One capture: ``frames`` new frames (default: :data:`~farm_core.force.marker_reference.REFERENCE_SECONDS`
    of the sensor) without contact, median-combined and checked
    (:func:`farm_core.force.marker_reference.reference_from_frames`); finishing saves a timestamped copy and
    then the PNG the rig points to, and gives it to the sensor when it takes one (``set_marker_reference``).
    A failed capture raises and leaves the flow at the same step."""

    kind = "tactile-reference"

    def __init__(
        self, sensor: TactileSensor, calibration_dir: str | Path, frames: int | None = None, timeout_s: float = 1.0
    ) -> None:
        from farm_core.force.marker_reference import REFERENCE_SECONDS

        super().__init__(calibration_dir, 1)
        self.sensor = sensor
        self.frames = int(frames if frames is not None else max(1, round(REFERENCE_SECONDS * sensor.rate_hz)))
        if self.frames < 1:
            raise ConfigurationError(f"a tactile reference needs at least 1 frame, got {self.frames}")
        self.timeout_s = timeout_s
        self.reference: MarkerReference | None = None

    def _instruction(self) -> str:
        seconds = self.frames / max(self.sensor.rate_hz, 1e-6)
        return (
            f"Lift everything off the gel of '{self.sensor.name}' (nothing may touch it), then capture: {self.frames} "
            f"frames (about {seconds:.1f} s) make this sensor's marker reference."
        )

    def _on_start(self) -> None:
        self.sensor.read(timeout_s=self.timeout_s)

    def _capture(self) -> dict[str, Any]:
        from farm_core.force.marker_reference import reference_from_frames

        images = []
        for _ in range(self.frames):
            frame = self.sensor.read(timeout_s=self.timeout_s)
            if frame.image is None:
                raise CalibrationError(f"tactile sensor '{self.sensor.name}' delivers frames without an image")
            images.append(frame.image)
        self.reference, check = reference_from_frames(images)
        return {"frames": len(images), **check.to_json()}

    def _solve(self) -> dict[str, Any]:
        from farm_core.force.marker_reference import save_marker_reference

        if self.reference is None:
            raise CalibrationError("tactile reference: nothing captured yet")
        target = self.calibration_dir / TACTILE_REFERENCE_PNG
        stamp = _dt.datetime.now(_dt.UTC).strftime("%Y%m%dT%H%M%SZ")
        # the kept copy first: whatever fails later, this capture is on disk
        save_marker_reference(self.reference, self.calibration_dir / f"{target.stem}-{stamp}.png")
        path = save_marker_reference(self.reference, target).resolve()
        setter = getattr(self.sensor, "set_marker_reference", None)
        if callable(setter):
            setter(self.reference)
        return {"image": str(path), "digest": self.reference.digest, "sensor": self.sensor.name, **self.samples[-1]}


def camera_intrinsics(camera: Camera) -> CameraIntrinsics:
    """The camera's pinhole intrinsics, from its ``intrinsics()`` ((fx, fy, cx, cy) or with distortion)."""
    get = getattr(camera, "intrinsics", None)
    if get is None:
        raise ConfigurationError(f"camera '{camera.name}' does not report intrinsics; the ArUco width needs them")
    values = tuple(get())
    if len(values) == 5:
        fx, fy, cx, cy, dist = values
        return CameraIntrinsics(float(fx), float(fy), float(cx), float(cy), tuple(dist))
    fx, fy, cx, cy = values
    return CameraIntrinsics(float(fx), float(fy), float(cx), float(cy))


def make_flow(
    kind: str,
    rig: Any,
    calibration_dir: str | Path,
    *,
    steps: int = 12,
    settle_s: float = 0.5,
    marker_size_m: float = 0.012,
    offset_m: float = 0.0,
    aruco: ArucoWidthConfig | None = None,
    n_poses: int = 10,
    frames: int | None = None,
) -> CalibrationFlow:
    """A flow of ``kind`` (``width``, ``hand-eye`` or ``tactile-reference``) on a rig whose needed devices
    are connected (``tactile-reference``: ``rig.tactile``, ``frames`` of it).

    ``width`` needs ``rig.gripper`` and ``rig.camera`` (ArUco markers of ``marker_size_m``, centre distance
    ``offset_m`` with the fingers closed, or a whole ``aruco`` config); ``hand-eye`` needs ``rig.arm`` and ``rig.pose``.
    """
    needs = {"width": ("gripper", "camera"), "hand-eye": ("arm", "pose"), "tactile-reference": ("tactile",)}
    if kind not in needs:
        raise ConfigurationError(f"unknown calibration '{kind}' (known: {', '.join(needs)})")
    missing = [k for k in needs[kind] if getattr(rig, k, None) is None]
    if missing:
        raise ConfigurationError(f"rig '{rig.name}' has no {', '.join(missing)}: this calibration needs them")
    if kind == "width":
        gripper, camera = rig.gripper, rig.camera
        config = aruco or ArucoWidthConfig(camera_intrinsics(camera), marker_size_m, width_offset_m=offset_m)
        wm = gripper.width_map
        sweep = SweepConfig(
            open_ticks=wm.ticks(wm.max_width_m), closed_ticks=wm.ticks(wm.min_width_m), steps=steps, settle_s=settle_s
        )
        return WidthCalibrationFlow(gripper, aruco_width_source(camera, config), calibration_dir, sweep=sweep)
    if kind == "tactile-reference":
        return TactileReferenceFlow(rig.tactile, calibration_dir, frames=frames)
    return HandEyeCalibrationFlow(rig.arm, rig.pose, calibration_dir, n_poses=n_poses)
