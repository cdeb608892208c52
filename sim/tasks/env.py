"""The task environment: one FARM task on the simulated rig, Gymnasium style.

``env.reset(seed=...) -> (obs, info)`` and ``env.step(action) -> (obs, reward, terminated, truncated, info)``.

Action: the 11-dim FARM action (``farm_core.datasets.schema.ACTION_NAMES["farm"]``): absolute target
end-effector pose in the world (= robot base) frame, position (m) + 6D rotation (first two columns of the
rotation matrix), target grip width (m) and target grip force (N, FEATS sign: negative = squeeze). The
pose goes to the simulated arm (mocap + soft weld, speed limited); width and force go to the gripper
controller (:class:`farm_core.control.dual_mode.DualModeController` on the simulated XL430), which runs
once per tactile frame (25 Hz) on the pad's total normal force.

Observation (a dict):

* ``image``: wrist camera HxWx3 uint8 RGB (``EnvConfig.image_size``; None when ``render_images`` is off)
* ``tactile_grid``: 3x24x32 float64 ground-truth force distribution (shear x, shear y, normal z; N per
  cell; FEATS sign), None when ``tactile_grid`` is off
* ``tactile_image``: 240x320x3 uint8 simulated GelSight Mini frame (``sim.tactile``), only with
  ``EnvConfig.tactile_image``, else None
* ``force_n``: (3,) total force on the gel pad (sensor frame, FEATS sign); ``force_z_n``: its normal part
* ``width_m``: finger gap (m); ``pose``: (9,) ee position + 6D rotation; ``T_world_ee``: 4x4
* ``state``: (11,) the FARM policy state (force_z, width, pose 9); ``t_ns``: sim clock (ns)

``info`` always holds ``time_s``, ``peak_force_n`` (largest pad normal force magnitude so far, N >= 0),
``gripper_mode``; once ``terminated`` or ``truncated`` also ``success`` (bool), ``failure`` (one of
:data:`sim.tasks.base.FAILURES` or None) and ``detail``. Reward is 1.0 on the successful step, else 0.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Literal

import mujoco
import numpy as np
import numpy.typing as npt

from farm_core.control.dual_mode import DualModeConfig, DualModeController
from farm_core.control.rotation import matrix_from_pose9, pose9_from_matrix
from farm_core.datasets.schema import ACTION_NAMES
from farm_core.errors import ConfigurationError
from sim.contact import TactileRenderer
from sim.contact_loads import torque_magnitude_nm
from sim.devices import SimGripper
from sim.tasks.base import FloatArray, SimTask, TaskOutcome
from sim.world import SimWorld
from sim.world_config import WorldConfig

ACTION_DIM = len(ACTION_NAMES["farm"])
Scheme = Literal["dual", "width", "binary"]

#: the target position is clipped to this box (world frame, m) before it reaches the arm
WORKSPACE_MIN_M = (0.15, -0.45, 0.0)
WORKSPACE_MAX_M = (0.8, 0.45, 0.5)


@dataclass(frozen=True)
class EnvConfig:
    """Environment settings.

    ``control_period_s``: simulated time one ``step`` advances (a multiple of the 25 Hz tactile period
    is best). ``controller_rate_hz``: gripper controller rate (one step per tactile frame).
    ``image_size``: (width, height) of ``obs["image"]``. ``render_images``/``tactile_grid``: produce the
    wrist image / dense grid in every observation (both render, so scripted experts switch them off);
    ``tactile_image``: also the simulated GelSight RGB frame (the tactile-aware baseline's input).
    ``scheme``: gripper controller scheme of :class:`DualModeController`.
    ``binary_closed_below_m``: with the ``binary`` scheme an action's target width below this means
    "closed" (the vision-only gripper command), otherwise "open".
    The gripper's speed is the simulated XL430's Profile Velocity,
    ``world.gripper_profile_velocity_ticks_s`` (:class:`sim.world_config.WorldConfig`).
    """

    control_period_s: float = 0.04
    controller_rate_hz: float = 25.0
    image_size: tuple[int, int] = (96, 96)
    render_images: bool = True
    tactile_grid: bool = True
    tactile_image: bool = False
    scheme: Scheme = "dual"
    binary_closed_below_m: float = 0.044
    controller: DualModeConfig = field(default_factory=DualModeConfig)
    world: WorldConfig = field(default_factory=WorldConfig)

    def __post_init__(self) -> None:
        if self.control_period_s <= 0:
            raise ConfigurationError("EnvConfig.control_period_s must be > 0")
        if self.controller_rate_hz <= 0:
            raise ConfigurationError("EnvConfig.controller_rate_hz must be > 0")


class TaskEnv:
    """One task on the simulated rig (see the module docstring)."""

    def __init__(
        self, task: SimTask, config: EnvConfig | None = None, force_estimator: Callable[[SimWorld], float] | None = None
    ) -> None:
        """``force_estimator(world) -> N`` replaces the ground-truth pad normal total (FEATS sign) that the
        gripper controller closes its loop on (e.g. FEATS on the rendered GelSight frame)."""
        self.task = task
        self.force_estimator = force_estimator
        self.config = config or EnvConfig()
        self.world = SimWorld(self.config.world, fragments=[task.fragment()])
        task.bind(self.world.model)
        self.world.add_reset_hook(self._on_reset)
        self.world.add_pre_step_hook(self._pre_step)
        self.world.add_post_step_hook(self._post_step)
        self.gripper = SimGripper(f"{task.name}.gripper", self.world)
        self.gripper.connect()
        self.controller = DualModeController(self.gripper, self.config.controller, scheme=self.config.scheme)
        self._ctrl_period_s = 1.0 / self.config.controller_rate_hz
        self._next_ctrl_s = 0.0
        self._done = False
        self._outcome: TaskOutcome | None = None
        self._peak_force_n = 0.0
        self._peak_torque_nm = 0.0
        self._safety: str | None = None
        self._last_action: FloatArray | None = None
        self._scene_renderer: mujoco.Renderer | None = None
        self._scene_opt: mujoco.MjvOption | None = None
        self._tactile_renderer: TactileRenderer | None = None
        self._seed: int | None = None

    # -- hooks --------------------------------------------------------------------------------------
    def _on_reset(self, world: SimWorld, rng: np.random.Generator) -> None:
        self.task.reset(world.model, world.data, rng)

    def _pre_step(self, world: SimWorld) -> None:
        self.task.apply_forces(world.model, world.data)

    def _post_step(self, world: SimWorld) -> None:
        m, d = world.model, world.data
        self.task.after_step(m, d)
        limit = self.task.config.ee_torque_limit_nm
        if self._safety is not None or limit <= 0:
            self._peak_force_n = max(self._peak_force_n, -float(world.pad_force_n()[2]))
            return
        # both loads from one pass over the contacts: this runs every physics step
        pad, wrench = world.contact_loads(d.site_xpos[self.task.rig.flange_site])
        self._peak_force_n = max(self._peak_force_n, -float(pad[2]))
        torque = torque_magnitude_nm(wrench)
        self._peak_torque_nm = max(self._peak_torque_nm, torque)
        if torque > limit:
            self._safety = f"end-effector torque {torque:.2f} N m exceeded the {limit:.2f} N m limit"

    def _force_estimate_n(self) -> float:
        """The total normal force (N, FEATS sign) the gripper controller sees this tactile frame."""
        if self.force_estimator is not None:
            return float(self.force_estimator(self.world))
        return float(self.world.pad_force_n()[2])

    def flange_torque_nm(self) -> float:
        """Magnitude of the external contact torque on the gripper about the arm flange (N m)."""
        return torque_magnitude_nm(self.world.ee_wrench(self.world.data.site_xpos[self.task.rig.flange_site]))

    # -- gym API ------------------------------------------------------------------------------------
    def reset(
        self, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, Any], dict[str, Any]]:
        """New episode: the rig at home, the task randomised from ``seed``; returns (obs, info)."""
        self._seed = seed
        self._done = False
        self._outcome = None
        self._peak_force_n = 0.0
        self._peak_torque_nm = 0.0
        self._safety = None
        self.controller.reset()
        self.world.reset(seed)
        self._next_ctrl_s = 0.0
        T = self.world.ee_pose()
        self._last_action = np.concatenate([pose9_from_matrix(T), [self.world.finger_gap_m(), 0.0]])
        self._set_gripper_target(self.world.finger_gap_m(), 0.0)
        return self._obs(), self._info()

    def step(self, action: npt.ArrayLike) -> tuple[dict[str, Any], float, bool, bool, dict[str, Any]]:
        """Apply one 11-dim FARM action for ``control_period_s`` of simulated time."""
        if self._done:
            raise ConfigurationError("the episode is over: call reset() before step()")
        a = np.asarray(action, dtype=np.float64).reshape(-1)
        if a.shape != (ACTION_DIM,) or not np.all(np.isfinite(a)):
            raise ConfigurationError(
                f"action must be {ACTION_DIM} finite numbers {ACTION_NAMES['farm']}, got shape {a.shape}"
            )
        T = matrix_from_pose9(a[:9])
        T[:3, 3] = np.clip(T[:3, 3], WORKSPACE_MIN_M, WORKSPACE_MAX_M)
        self.world.set_ee_target(T)
        self._set_gripper_target(float(a[9]), float(a[10]))
        self._last_action = a.copy()
        w = self.world
        t_end = w.time_s + self.config.control_period_s - 1e-9
        while w.time_s < t_end and self._safety is None:
            if w.time_s >= self._next_ctrl_s - 1e-9:
                self.controller.step(self._force_estimate_n(), dt_s=self._ctrl_period_s, t_ns=w.now_ns())
                self._next_ctrl_s += self._ctrl_period_s
            w.step(1)
        terminated, truncated = False, False
        outcome: TaskOutcome | None = None
        if self._safety is not None:
            # a failure that happened first (the key already out, the grape already crushed) is the cause
            outcome = self.task.recorded_failure() or TaskOutcome(False, "safety_stop", self._safety)
            w.set_ee_target(w.ee_pose())
        else:
            outcome = self.task.check(w.model, w.data)
        if outcome is not None:
            terminated = True
        elif w.time_s >= self.task.config.max_duration_s - 1e-9:
            outcome = self.task.timeout_outcome(w.model, w.data)
            truncated = True
        self._outcome = outcome
        self._done = terminated or truncated
        reward = 1.0 if (outcome is not None and outcome.success) else 0.0
        return self._obs(), reward, terminated, truncated, self._info()

    def _set_gripper_target(self, width_m: float, force_n: float) -> None:
        """Hand the action's gripper part to the controller; the binary scheme closes below a width."""
        if self.config.scheme == "binary":
            self.controller.set_binary_target(width_m < self.config.binary_closed_below_m)
        else:
            self.controller.set_target(width_m, force_n)

    # -- observation ----------------------------------------------------------------------------
    def _obs(self) -> dict[str, Any]:
        w, c = self.world, self.config
        T = w.ee_pose()
        pose = pose9_from_matrix(T)
        force = w.pad_force_n()
        width = w.finger_gap_m()
        contact = w.gel_contact() if (c.tactile_grid or c.tactile_image) else None
        grid = contact.grid_n if (contact is not None and c.tactile_grid) else None
        tactile_image = None
        if contact is not None and c.tactile_image:
            if self._tactile_renderer is None:
                from sim.rig import default_tactile_renderer

                self._tactile_renderer = default_tactile_renderer()
                if self._tactile_renderer is None:
                    raise ConfigurationError(
                        "EnvConfig.tactile_image needs the GelSight renderer (sim.tactile.render), which is missing"
                    )
            tactile_image = self._tactile_renderer(contact)
        image = w.render_wrist(*c.image_size) if c.render_images else None
        return {
            "image": image,
            "tactile_grid": grid,
            "tactile_image": tactile_image,
            "force_n": force,
            "force_z_n": float(force[2]),
            "width_m": width,
            "pose": pose,
            "T_world_ee": T,
            "state": np.concatenate([[force[2], width], pose]),
            "t_ns": w.now_ns(),
        }

    def _info(self) -> dict[str, Any]:
        info: dict[str, Any] = {
            "time_s": self.world.time_s,
            "peak_force_n": self._peak_force_n,
            "peak_flange_torque_nm": self._peak_torque_nm,
            "gripper_mode": self.controller.mode.value,
            "seed": self._seed,
        }
        if self._outcome is not None:
            info["success"] = self._outcome.success
            info["failure"] = self._outcome.failure
            info["detail"] = self._outcome.detail
        return info

    # -- helpers for experts, videos and tests --------------------------------------------------
    def observation(self) -> dict[str, Any]:
        """The observation of the current state (as ``reset``/``step`` return it)."""
        return self._obs()

    @property
    def seed(self) -> int | None:
        """The seed of the current episode (None: reset without one)."""
        return self._seed

    def privileged(self) -> dict[str, Any]:
        """Task state a scripted expert may use for motion (object poses, parameters)."""
        return self.task.privileged(self.world.model, self.world.data)

    @property
    def done(self) -> bool:
        return self._done

    def render_scene(self, width: int = 320, height: int = 240) -> npt.NDArray[np.uint8]:
        """The outside camera (``<task>_scene_cam``) as HxWx3 uint8 RGB, rendered on the calling thread."""
        r = self._scene_renderer
        if r is None or r.width != width or r.height != height:
            if r is not None:
                r.close()
            r = mujoco.Renderer(self.world.model, height=height, width=width)
            self._scene_renderer = r
        if self._scene_opt is None:
            self._scene_opt = mujoco.MjvOption()
            for g in range(4):  # task objects (0-2) and the gripper (3)
                self._scene_opt.geomgroup[g] = 1
        r.update_scene(self.world.data, camera=f"{self.task.name}_scene_cam", scene_option=self._scene_opt)
        return np.ascontiguousarray(r.render(), dtype=np.uint8)

    def render_wrist(self, width: int = 320, height: int = 240) -> npt.NDArray[np.uint8]:
        """The wrist camera at any size (for videos)."""
        return self.world.render_wrist(width, height)

    def close(self) -> None:
        """Free renderers and the gripper device."""
        if self._scene_renderer is not None:
            self._scene_renderer.close()
            self._scene_renderer = None
        self.gripper.disconnect()
        self.world.close()
