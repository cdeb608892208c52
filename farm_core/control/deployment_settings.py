"""What a hardware rig file says about deploying a policy on it: the ``[safety]`` and ``[deployment]`` tables.

``[safety]`` (robot base frame; m, m/s, rad/s, N, N m, s)::

    workspace_min_m = [0.2, -0.5, 0.0]   # targets outside the box are clamped into it
    workspace_max_m = [0.8, 0.5, 0.7]
    max_linear_speed_m_s = 0.25          # the step between two targets is clamped to this speed
    max_angular_speed_rad_s = 1.0
    max_force_n = 40.0                   # an external force or torque above these ends the rollout
    max_torque_nm = 4.0
    max_sensor_age_s = 0.2               # a camera or tactile frame older than this ends the rollout
    max_squeeze_n = 8.0                  # the force target the gripper may squeeze with (N, magnitude)

``[deployment]``::

    start_position_m = [0.45, 0.0, 0.35] # where the arm goes before every rollout (None: where it is
    start_rotation_xyzw = [1, 0, 0, 0]   #   when the run starts; the rotation likewise)
    hand_eye = "data/calibration/hand_eye.json"   # policy (tracker) frame -> robot base; None: identity
    inference_device = "cpu"             # torch device of the inference process
    inference_threads = 1

Every field has a default, so a rig file without the tables deploys with the defaults of
:class:`~farm_core.control.safety.SafetyConfig` (``docs/design.md``, "Safety"). The gripper's own squeeze
cap is the XL430's ``pwm_limit`` in ``[devices.gripper]``; franky's force reaction is ``force_limit_n`` in
``[devices.arm]``. :func:`safety_summary` puts them all in one place for ``farm doctor``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from farm_core.control.safety import SafetyConfig
from farm_core.errors import CalibrationError, ConfigurationError

FloatArray = npt.NDArray[np.float64]
Vec3 = tuple[float, float, float]


class SafetySettings(BaseModel):
    """The rig file's ``[safety]`` table (see the module docstring for units and meaning)."""

    model_config = ConfigDict(extra="forbid")

    workspace_min_m: Vec3 = (0.2, -0.5, 0.0)
    workspace_max_m: Vec3 = (0.8, 0.5, 0.7)
    max_linear_speed_m_s: float = Field(default=0.25, gt=0.0, le=2.0)
    max_angular_speed_rad_s: float = Field(default=1.0, gt=0.0, le=6.0)
    max_force_n: float = Field(default=40.0, gt=0.0)
    max_torque_nm: float = Field(default=4.0, gt=0.0)
    max_sensor_age_s: float = Field(default=0.2, gt=0.0, le=5.0)
    max_squeeze_n: float | None = Field(default=None, gt=0.0)

    @model_validator(mode="after")
    def _box(self) -> SafetySettings:
        if any(hi <= lo for lo, hi in zip(self.workspace_min_m, self.workspace_max_m, strict=True)):
            raise ValueError("workspace_max_m must exceed workspace_min_m on every axis")
        return self

    def limits(self) -> SafetyConfig:
        """The runner's :class:`SafetyConfig` of these settings."""
        return SafetyConfig(
            workspace_min_m=self.workspace_min_m,
            workspace_max_m=self.workspace_max_m,
            max_linear_speed_m_s=self.max_linear_speed_m_s,
            max_angular_speed_rad_s=self.max_angular_speed_rad_s,
            max_force_n=self.max_force_n,
            max_torque_nm=self.max_torque_nm,
        )


class DeploymentSettings(BaseModel):
    """The rig file's ``[deployment]`` table (see the module docstring)."""

    model_config = ConfigDict(extra="forbid")

    start_position_m: Vec3 | None = None
    start_rotation_xyzw: tuple[float, float, float, float] | None = None
    hand_eye: str | None = None
    inference_device: str = "cpu"
    inference_threads: int = Field(default=1, ge=1, le=64)

    def start_pose(self, current: FloatArray) -> FloatArray:
        """The 4x4 start pose in the robot base: the configured position and rotation, each falling back to
        ``current`` (the arm's pose when the run starts)."""
        T = np.array(current, dtype=np.float64)
        if self.start_position_m is not None:
            T[:3, 3] = self.start_position_m
        if self.start_rotation_xyzw is not None:
            from scipy.spatial.transform import Rotation

            T[:3, :3] = Rotation.from_quat(self.start_rotation_xyzw).as_matrix()
        return T

    def frames(self) -> tuple[FloatArray, FloatArray]:
        """``(T_base_policy, T_body_ee)`` for :class:`~farm_core.control.runner_config.RunnerConfig`: the
        hand-eye calibration's ``T_base_tracker`` and the inverse of its ``T_ee_body`` (identity without one)."""
        if self.hand_eye is None:
            return np.eye(4), np.eye(4)
        from farm_core.calibration.hand_eye import invert, load_hand_eye

        path = Path(self.hand_eye)
        if not path.is_file():
            raise CalibrationError(
                f"[deployment] hand_eye '{path}' does not exist: run `farm calibrate hand-eye --rig FILE`"
            )
        result = load_hand_eye(path)
        return np.asarray(result.T_base_tracker, dtype=np.float64), invert(np.asarray(result.T_ee_body))


def _parse(model: type[BaseModel], table: dict[str, Any] | None, where: str) -> Any:
    from farm_core.rig.config import format_validation_error

    try:
        return model.model_validate(table or {})
    except ValidationError as err:
        raise ConfigurationError(format_validation_error(f"{where}.", err)) from err


def parse_safety(table: dict[str, Any] | None, source: str = "<rig>") -> SafetySettings:
    """Validate a ``[safety]`` table (None: the defaults); ConfigurationError names each bad field."""
    settings: SafetySettings = _parse(SafetySettings, table, f"{source}: safety")
    return settings


def parse_deployment(table: dict[str, Any] | None, source: str = "<rig>") -> DeploymentSettings:
    """Validate a ``[deployment]`` table (None: the defaults); ConfigurationError names each bad field."""
    settings: DeploymentSettings = _parse(DeploymentSettings, table, f"{source}: deployment")
    return settings


def safety_summary(
    safety: SafetySettings, deployment: DeploymentSettings, devices: dict[str, dict[str, Any]]
) -> dict[str, Any]:
    """Everything that keeps a rollout safe on this rig, for ``farm doctor``: the ``[safety]`` limits, the
    gripper's squeeze cap (XL430 ``pwm_limit``), franky's force reaction (``force_limit_n``), the start
    pose and whether a hand-eye calibration maps the policy's frame (``devices``: kind -> driver settings)."""
    gripper, arm = devices.get("gripper", {}), devices.get("arm", {})
    return {
        **safety.model_dump(mode="json"),
        "gripper_pwm_limit": gripper.get("pwm_limit"),
        "arm_force_limit_n": arm.get("force_limit_n"),
        "start_position_m": list(deployment.start_position_m) if deployment.start_position_m else None,
        "hand_eye": deployment.hand_eye,
    }
