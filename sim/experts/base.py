"""Scripted experts: the skilled person with the hand-held gripper, as a policy over the task environment.

An expert may look at the simulation's privileged state to know where things are (its eyes), but it
regulates the grip by feel: the target grip force it commands is the force a person aims for, and every
decision about contact (has the gripper closed on the object? is the screw tight?) is taken from the
pad's measured total normal force in the observation, never from the physics' ground truth. It outputs
the same 11-dim FARM action a policy does: absolute ee pose (position + 6D rotation), target width,
target force (N, FEATS sign).

``binary=True`` gives the vision-only baseline's gripper: it moves the same way, but its gripper is
either fully open or fully closed (target width 0, no force target) and it never uses touch.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from farm_core.control.rotation import axis_angle_from_matrix, matrix_from_axis_angle, pose9_from_matrix
from farm_core.eval.episode import EpisodeHook, run_episode
from sim.tasks.env import TaskEnv

FloatArray = npt.NDArray[np.float64]

#: the pad normal force (N, magnitude) above which the expert feels contact
CONTACT_FEEL_N = 0.35
#: once contact is felt the width target stays this far inside the contact width (m), enough for the
#: position loop alone to press harder than the controller's force-mode threshold
SQUEEZE_MARGIN_M = 0.0015
#: largest error (m) of the expert's first aim at its pre-grasp point, across the approach axis: like a
#: person, it reaches roughly toward the object, then aligns by sight before the final approach, so the
#: demonstrations hold off-centre views and the corrections they call for (without them a policy that
#: arrives a centimetre off has never seen how to recover: the covariate shift of behaviour cloning)
AIM_ERROR_M = 0.025
#: the random stream (with the episode seed) the aim error is drawn from
_AIM_STREAM = 0xA1


@dataclass(frozen=True)
class MotionLimits:
    """How fast the expert moves its commanded pose: linear (m/s) and angular (rad/s)."""

    speed_m_s: float = 0.12
    angular_speed_rad_s: float = 1.2


class PoseCommand:
    """The commanded ee pose, moved toward a goal at bounded speed every control step."""

    def __init__(self, T: FloatArray, limits: MotionLimits, dt_s: float) -> None:
        self.pos = np.array(T[:3, 3], dtype=np.float64)
        self.R = np.array(T[:3, :3], dtype=np.float64)
        self.limits = limits
        self.dt_s = dt_s

    def toward(self, pos: FloatArray, R: FloatArray | None = None, speed_scale: float = 1.0) -> bool:
        """Move one step toward (pos, R); True when the command has reached it."""
        d = np.asarray(pos, dtype=np.float64) - self.pos
        dist = float(np.linalg.norm(d))
        step = self.limits.speed_m_s * speed_scale * self.dt_s
        self.pos = self.pos + (d if dist <= step else d * (step / dist))
        done = dist <= step
        if R is not None:
            rel = axis_angle_from_matrix(self.R.T @ R)
            ang = float(np.linalg.norm(rel))
            astep = self.limits.angular_speed_rad_s * speed_scale * self.dt_s
            if ang <= astep:
                self.R = np.array(R, dtype=np.float64)
            else:
                self.R = self.R @ matrix_from_axis_angle(rel * (astep / ang))
                done = False
        return done

    def matrix(self) -> FloatArray:
        T = np.eye(4)
        T[:3, :3] = self.R
        T[:3, 3] = self.pos
        return T


class Expert(ABC):
    """A scripted policy for one task; call :meth:`reset` after ``env.reset`` and :meth:`act` every step."""

    task_name: str = ""

    def __init__(
        self, binary: bool = False, limits: MotionLimits | None = None, aim_error_m: float = AIM_ERROR_M
    ) -> None:
        self.binary = binary
        self.limits = limits or MotionLimits()
        self.aim_error_m = aim_error_m
        self._aim_unit = np.zeros(2)
        self.env: TaskEnv | None = None
        self.cmd: PoseCommand | None = None
        self.phase = "start"
        self.phase_t = 0.0
        self.t = 0.0
        self.width_cmd = 0.088
        self.force_cmd = 0.0
        self.contact_width_m: float | None = None
        self.pad_back_m = 0.0

    @property
    def name(self) -> str:
        return "expert-binary" if self.binary else "expert"

    def reset(self, env: TaskEnv, obs: dict[str, Any]) -> None:
        """Start a new episode on ``env`` (already reset) from its first observation."""
        self.env = env
        self.dt = env.config.control_period_s
        self.cmd = PoseCommand(obs["T_world_ee"], self.limits, self.dt)
        #: TCP -> pad centre distance along the approach axis (m): where the fingers pinch
        self.pad_back_m = env.task.rig.pad_back_m
        self.phase = "start"
        self.phase_t = 0.0
        self.t = 0.0
        self.width_cmd = float(obs["width_m"])
        self.force_cmd = 0.0
        self.contact_width_m = None
        self._aim_unit = self._draw_aim(env.seed)
        self._reset()

    def _draw_aim(self, seed: int | None) -> FloatArray:
        """This episode's aim error as (a, b) in units of ``aim_error_m``, uniform over the unit disc."""
        rng = np.random.default_rng(None if seed is None else [int(seed), _AIM_STREAM])
        r, theta = float(np.sqrt(rng.uniform())), float(rng.uniform(0.0, 2.0 * np.pi))
        return np.array([r * np.cos(theta), r * np.sin(theta)])

    def aimed(self, point: FloatArray, R: FloatArray) -> FloatArray:
        """``point`` (world, m) moved by this episode's aim error across the approach axis ``R[:, 2]``
        (along the gripper's x and y axes): where the expert first reaches before it aligns."""
        a, b = self._aim_unit * self.aim_error_m
        return np.asarray(point, dtype=np.float64) + a * R[:, 0] + b * R[:, 1]

    def _reset(self) -> None:  # noqa: B027 (optional hook)
        """Task-specific episode state."""

    def goto(self, phase: str) -> None:
        self.phase = phase
        self.phase_t = 0.0

    def act(self, obs: dict[str, Any], info: dict[str, Any]) -> FloatArray:
        """The next 11-dim FARM action."""
        assert self.env is not None and self.cmd is not None, "call reset(env, obs) first"
        self._act(obs, self.env.privileged())
        self.t += self.dt
        self.phase_t += self.dt
        return np.concatenate([pose9_from_matrix(self.cmd.matrix()), [self.width_cmd, self.force_cmd]])

    @abstractmethod
    def _act(self, obs: dict[str, Any], priv: dict[str, Any]) -> None:
        """Update ``self.cmd`` (pose), ``self.width_cmd`` and ``self.force_cmd``."""

    # -- gripper by feel ------------------------------------------------------------------------
    def squeeze(
        self, obs: dict[str, Any], object_width_m: float, force_n: float, close_speed_m_s: float = 0.03
    ) -> bool:
        """Close on an object of about ``object_width_m`` and hold ``force_n`` (FEATS sign, < 0).

        The width target closes at ``close_speed_m_s`` until contact is felt, then stays a little inside
        the felt contact width so that the controller's force loop (active once the pad feels more than
        its threshold) regulates the grip. Binary: command fully closed. Returns True once contact is felt.
        """
        if self.binary:
            self.width_cmd, self.force_cmd = 0.0, 0.0
            return float(obs["width_m"]) < object_width_m + 0.002
        felt = -float(obs["force_z_n"]) > CONTACT_FEEL_N
        self.force_cmd = force_n
        floor = max(object_width_m - 0.006, 0.0)
        if felt and self.contact_width_m is None:
            self.contact_width_m = float(obs["width_m"])
        if self.contact_width_m is not None:
            self.width_cmd = max(self.contact_width_m - SQUEEZE_MARGIN_M, floor)
        else:
            self.width_cmd = max(self.width_cmd - close_speed_m_s * self.dt, floor)
        return felt

    def release(self, width_m: float = 0.07) -> None:
        """Open the gripper (no force target); the next squeeze feels for contact again."""
        self.contact_width_m = None
        self.width_cmd, self.force_cmd = (0.088 if self.binary else width_m), 0.0

    def squeeze_settled(self, obs: dict[str, Any], object_width_m: float, force_n: float, settle_s: float) -> bool:
        """:meth:`squeeze`; True once contact has been felt for ``settle_s`` of this phase (the phase clock
        restarts while nothing is felt)."""
        felt = self.squeeze(obs, object_width_m, force_n)
        if not felt:
            self.phase_t = 0.0
        return felt and self.phase_t >= settle_s

    def release_waited(self, width_m: float, wait_s: float) -> bool:
        """:meth:`release`; True once this phase has lasted ``wait_s``."""
        self.release(width_m)
        return self.phase_t >= wait_s


def top_down(yaw_rad: float = 0.0) -> FloatArray:
    """Gripper rotation with the fingers pointing down and the pinch axis (x_ee) at ``yaw_rad`` from world y."""
    c, s = np.cos(yaw_rad), np.sin(yaw_rad)
    x = np.array([-s, c, 0.0])  # yaw 0: world +y
    z = np.array([0.0, 0.0, -1.0])
    y = np.cross(z, x)
    return np.stack([x, y, z], axis=1)


class _FrameHook(EpisodeHook):
    """Calls ``frame_cb(env, obs)`` after the reset and after every step."""

    def __init__(self, env: TaskEnv, frame_cb: Callable[[TaskEnv, dict[str, Any]], None]) -> None:
        self.env = env
        self.frame_cb = frame_cb

    def on_reset(self, obs: dict[str, Any], info: dict[str, Any]) -> None:
        self.frame_cb(self.env, obs)

    def after_step(self, obs: dict[str, Any], info: dict[str, Any]) -> None:
        self.frame_cb(self.env, obs)


def run_expert_episode(
    env: TaskEnv,
    expert: Expert,
    seed: int,
    frame_cb: Callable[[TaskEnv, dict[str, Any]], None] | None = None,
) -> dict[str, Any]:
    """Roll out one episode to its end (:func:`farm_core.eval.episode.run_episode`); returns the final info
    plus ``duration_s``. ``frame_cb(env, obs)`` after the reset and every step."""
    hooks = [_FrameHook(env, frame_cb)] if frame_cb is not None else []
    episode = run_episode(env, expert, seed, hooks=hooks)
    out = dict(episode.info)
    out["duration_s"] = float(episode.info["time_s"])
    return out
