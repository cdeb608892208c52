"""A grasp-and-hold task on the analytic spring model, in the Gymnasium-style task protocol.

A compliant object (a "grape") sits between the fingers. Each :meth:`SpringGraspEnv.step` executes one
policy action at the policy rate: the pose goes to the arm (after the safety clamp), the gripper part to a
:class:`~farm_core.control.dual_mode.DualModeController` that runs once per tactile frame while the model
advances. Success: the normal force stays inside ``[hold_max_n, hold_min_n]`` (FEATS sign, e.g. -6..-2 N)
for ``hold_s``; failure ``"crushed"`` when it goes below ``crush_n``; a truncated episode fails with
``"timeout"``. This is the control layer's own smoke task (the MuJoCo tasks live in ``sim.tasks``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from farm_core.control.actions import ActionLayout
from farm_core.control.dual_mode import DualModeConfig, DualModeController
from farm_core.control.observation import RigSnapshot, VariantObservationBuilder, ground_truth_force
from farm_core.control.rotation import pose9_from_matrix
from farm_core.control.safety import SafetyLimits
from farm_core.control.spring_model import SpringGripperParams, build_spring_rig
from farm_core.datasets.schema import FORCE_IMAGE, IMAGE_FEATURES, IMAGE_SIZE, Variant, check_variant
from farm_core.devices.samples import FloatArray
from farm_core.errors import ConfigurationError


def grid_force_image(grid_n: FloatArray) -> np.ndarray:
    """Plain force image for the spring grasp task: each channel of the 3x24x32 grid scaled by its max |value|
    to [0, 255] and resized to 96x96 (nearest). Not the dataset's normalisation; for smoke runs only."""
    g = np.asarray(grid_n, dtype=np.float64)
    img = np.zeros((g.shape[1], g.shape[2], 3))
    for c in range(3):
        m = float(np.max(np.abs(g[c])))
        img[..., c] = 0.0 if m == 0.0 else np.abs(g[c]) / m
    rows = np.arange(IMAGE_SIZE) * g.shape[1] // IMAGE_SIZE
    cols = np.arange(IMAGE_SIZE) * g.shape[2] // IMAGE_SIZE
    return np.asarray(np.round(img[rows][:, cols] * 255.0), dtype=np.uint8)


@dataclass(frozen=True)
class SpringGraspConfig:
    """Task parameters (SI, FEATS sign): hold window, crush limit, hold time, time limit, object."""

    hold_min_n: float = -2.0
    hold_max_n: float = -6.0
    crush_n: float = -10.0
    hold_s: float = 1.0
    max_time_s: float = 8.0
    policy_rate_hz: float = 7.0
    object_width_m: float = 0.02
    object_width_jitter_m: float = 0.004
    object_stiffness_n_per_m: float = 2500.0

    def __post_init__(self) -> None:
        if not self.crush_n < self.hold_max_n < self.hold_min_n < 0:
            raise ConfigurationError("SpringGraspConfig needs crush_n < hold_max_n < hold_min_n < 0 (FEATS sign)")


class SpringGraspEnv:
    """The grasp-and-hold task for one policy variant (its observation and action layouts)."""

    def __init__(
        self,
        variant: str = "farm",
        config: SpringGraspConfig | None = None,
        controller_config: DualModeConfig | None = None,
    ) -> None:
        self.variant: Variant = check_variant(variant)
        self.config = config or SpringGraspConfig()
        self.controller_config = controller_config or DualModeConfig()
        self.layout = ActionLayout.for_variant(self.variant)
        needs_force_image = FORCE_IMAGE in IMAGE_FEATURES[self.variant]
        self.observe = VariantObservationBuilder(self.variant, grid_force_image if needs_force_image else None)
        self.T_start = np.eye(4)
        self.T_start[:3, 3] = (0.5, 0.0, 0.3)
        self._rng = np.random.default_rng()
        self._build(self.config.object_width_m)

    def _build(self, object_width_m: float) -> None:
        c = self.config
        params = SpringGripperParams(
            object_width_m=object_width_m, object_stiffness_n_per_m=c.object_stiffness_n_per_m, initial_width_m=0.08
        )
        self.rig, self.model = build_spring_rig(params, realtime=False, T_base_ee0=self.T_start)
        self.rig.connect()
        self.gripper, self.arm, self.tactile = self.model.gripper, self.model.arm, self.model.tactile
        self.controller = DualModeController(self.gripper, self.controller_config, scheme=self.layout.gripper_scheme)
        self.safety = SafetyLimits()
        self._t_s = 0.0
        self._held_s = 0.0
        self._force_n = 0.0
        self._last_seq = -1
        self._last_target: FloatArray | None = None

    def _obs(self) -> dict[str, np.ndarray]:
        frame = self.tactile.read_latest(1e9) if self.tactile.sample_count else None
        snap = RigSnapshot(
            t_ns=self.rig.clock.now_ns(),
            T_policy_body=self.arm.current_pose(),
            tactile=frame,
            force=ground_truth_force(frame) if frame is not None else None,
            gripper=self.gripper.read_latest(1e9),
        )
        return self.observe(snap)

    def _info(self, success: bool = False, failure: str | None = None) -> dict[str, object]:
        return {
            "success": success,
            "failure": failure,
            "force_z_n": self._force_n,
            "time_s": self._t_s,
            "mode": self.controller.mode.value,
            "width_m": self.gripper.width(),
            "pose9": pose9_from_matrix(self.arm.current_pose()),
        }

    def reset(self, *, seed: int | None = None) -> tuple[dict[str, np.ndarray], dict[str, object]]:
        self._rng = np.random.default_rng(seed)
        c = self.config
        self.rig.disconnect()
        width = c.object_width_m + float(self._rng.uniform(-1.0, 1.0)) * c.object_width_jitter_m
        self._build(width)
        self.model.advance(1.0 / self.tactile.rate_hz)
        return self._obs(), self._info()

    def step(self, action: np.ndarray) -> tuple[dict[str, np.ndarray], float, bool, bool, dict[str, object]]:
        c = self.config
        a = self.layout.decode(action)
        period = 1.0 / c.policy_rate_hz
        prev = self._last_target if self._last_target is not None else self.arm.current_pose()
        T_safe, _ = self.safety.clamp_target(a.T_policy_body, prev, period)
        self.arm.send_target(T_safe)
        self._last_target = T_safe
        if a.closed is not None:
            self.controller.set_binary_target(a.closed)
        elif a.width_m is not None:
            self.controller.set_target(a.width_m, a.force_n)
        frame_dt = 1.0 / self.tactile.rate_hz
        t_end = self._t_s + period
        while self._t_s < t_end - 1e-9:
            h = min(frame_dt, t_end - self._t_s)
            self.model.advance(h)
            self._t_s += h
            frame = self.tactile.read_latest(1e9)
            if frame.seq != self._last_seq:
                self._last_seq = frame.seq
                est = ground_truth_force(frame)
                self.controller.step(est.normal_n, dt_s=frame_dt, t_ns=frame.t_ns)
            self._force_n = self.gripper.contact_force_n()
            if self._force_n < c.crush_n:
                return self._obs(), 0.0, True, False, self._info(failure="crushed")
            if c.hold_max_n <= self._force_n <= c.hold_min_n:
                self._held_s += h
            else:
                self._held_s = 0.0
            if self._held_s >= c.hold_s:
                return self._obs(), 1.0, True, False, self._info(success=True)
        truncated = self._t_s >= c.max_time_s
        return self._obs(), 0.0, False, truncated, self._info(failure="timeout" if truncated else None)

    def close(self) -> None:
        self.rig.disconnect()
