"""The simulated XL430 that drives the gripper: goal position in ticks, its profile generator, torque
on/off, and the present position, load and finger gap read back from the MuJoCo fingers.

Ticks: 0 (open) .. ``ticks_max`` (closed) over the driven finger's stroke. The world calls
:class:`GripperMotor` under its lock, except where a method says it needs none.
"""

from __future__ import annotations

import mujoco

from sim.models import umi
from sim.models.umi import GripperModelConfig

#: Profile Velocity of the simulated XL430 (motor ticks per second): the finger gap moves at 0.18 m/s on the
#: 4095-tick, 0.088 m stroke (the full stroke in about 0.5 s), the speed the tasks and experts were tuned with
#: (about 8376 ticks/s = 123 rev/min = 536 units of the register's 0.229 rev/min).
XL430_PROFILE_VELOCITY_TICKS_S = 4095 / 0.088 * 0.18


class GripperMotor:
    """The gripper actuator of ``model`` / ``data`` as an XL430 in position mode.

    ``profile_step_ticks``: how far the profile generator's set point moves per physics step (0: no
    profile, the set point jumps to the goal).
    """

    def __init__(
        self,
        model: mujoco.MjModel,
        data: mujoco.MjData,
        mechanism: GripperModelConfig,
        ticks_max: int,
        profile_step_ticks: float,
    ) -> None:
        self._model = model
        self._data = data
        self._mechanism = mechanism
        self._ticks_max = ticks_max
        self._stroke_m = mechanism.stroke_per_finger_m
        self._act = model.actuator(umi.GRIPPER_ACTUATOR).id
        self._left_qadr = int(model.jnt_qposadr[model.joint(umi.LEFT_JOINT).id])
        self._right_qadr = int(model.jnt_qposadr[model.joint(umi.RIGHT_JOINT).id])
        self._goal_ticks = 0
        self._profile_ticks = 0.0
        self._profile_step_ticks = profile_step_ticks

    def reset(self) -> None:
        """Goal and set point at 0 (open), torque on."""
        self._goal_ticks = 0
        self._profile_ticks = 0.0
        self._data.ctrl[self._act] = 0.0
        self.set_torque(True)

    def set_goal_ticks(self, ticks: int) -> None:
        """Goal position, clamped to 0 .. ``ticks_max``; without a profile the set point goes there at once."""
        t = int(min(max(int(ticks), 0), self._ticks_max))
        self._goal_ticks = t
        if self._profile_step_ticks <= 0.0:
            self._profile_ticks = float(t)
            self._data.ctrl[self._act] = t / self._ticks_max * self._stroke_m

    @property
    def goal_ticks(self) -> int:
        """The last goal position in ticks."""
        return self._goal_ticks

    @property
    def profile_ticks(self) -> int:
        """The profile generator's set point in ticks."""
        return round(self._profile_ticks)

    def advance_profile(self) -> bool:
        """Move the gripper actuator's set point one step toward the goal at the profile velocity (the XL430's
        profile generator); True while it moves."""
        d = self._goal_ticks - self._profile_ticks
        if d == 0.0:
            return False
        step = self._profile_step_ticks
        self._profile_ticks += max(-step, min(step, d))
        self._data.ctrl[self._act] = round(self._profile_ticks) / self._ticks_max * self._stroke_m
        return True

    def set_torque(self, enabled: bool) -> None:
        """Enable or disable the actuator's group (flipping a bit: safe without the world lock)."""
        bit = 1 << umi.GRIPPER_ACTUATOR_GROUP
        if enabled:
            self._model.opt.disableactuator &= ~bit
        else:
            self._model.opt.disableactuator |= bit

    @property
    def torque_enabled(self) -> bool:
        """True while the gripper actuator's group is enabled (torque on)."""
        return not self._model.opt.disableactuator & (1 << umi.GRIPPER_ACTUATOR_GROUP)

    def present_ticks(self) -> int:
        """Motor position in ticks, from the driven (left) finger joint."""
        q = float(self._data.qpos[self._left_qadr])
        return round(q / self._stroke_m * self._ticks_max)

    def load(self) -> float:
        """Motor load in XL430 units (0.1 % of the force cap), positive when closing; 0 with torque off."""
        if not self.torque_enabled:
            return 0.0
        f = float(self._data.actuator_force[self._act])
        return f / self._mechanism.motor_force_max_n * 1000.0

    def finger_gap_m(self) -> float:
        """True gap between the gel surface and the dummy pad (m)."""
        d = self._data
        q = float(d.qpos[self._left_qadr]) + float(d.qpos[self._right_qadr])
        return self._mechanism.max_width_m - q
