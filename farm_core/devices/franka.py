"""The Franka arm through franky-control 2.0: streamed Cartesian targets tracked by Cartesian impedance.

The first :meth:`FrankyArm.send_target` starts franky's ``CartesianImpedanceTrackingMotion`` (seeded at
the current pose, run asynchronously on franky's 1 kHz thread); every later target only updates its
reference. A torque reaction on the estimated external force (``Measure.FORCE_X/Y/Z``, base frame) beyond
``force_limit_n`` replaces the tracker by franky's ``TorqueStopMotion``: the arm comes to rest, the driver
reports the reflex in :attr:`FrankyArm.error` and refuses targets until :meth:`FrankyArm.recover`.
libfranka's own collision reflexes (``collision_torque_threshold_nm``/``collision_force_threshold_n``)
surface the same way. A state thread publishes :class:`ArmState` (``O_T_EE``, ``O_F_ext_hat_K``) at
``state_rate_hz``. ``realtime = "enforce"`` requires a PREEMPT_RT kernel as libfranka recommends;
``"ignore"`` is for simulators and tests. ``relative_dynamics_factor`` scales franky's velocity,
acceleration and jerk limits (it applies to :meth:`FrankyArm.move_to`).
"""

from __future__ import annotations

import contextlib
import logging
import socket
import threading
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from farm_core.clock import Clock
from farm_core.devices.interfaces import Arm
from farm_core.devices.samples import ArmState, FloatArray
from farm_core.errors import CommunicationError, ConfigurationError, DeviceError, SafetyError

log = logging.getLogger(__name__)

#: libfranka's command port on the robot's Control unit
FCI_COMMAND_PORT = 1337


class FrankySettings(BaseModel):
    """``[devices.arm]`` settings of the ``franky`` driver (stiffness in N/m and N m/rad, forces in N)."""

    model_config = ConfigDict(extra="forbid")

    ip: str = "172.16.0.2"
    realtime: Literal["enforce", "ignore"] = "enforce"
    relative_dynamics_factor: float = Field(default=0.1, gt=0.0, le=1.0)
    translational_stiffness: float = Field(default=800.0, gt=0.0, le=3000.0)
    rotational_stiffness: float = Field(default=60.0, gt=0.0, le=300.0)
    force_limit_n: float = Field(default=25.0, gt=0.0)
    collision_torque_threshold_nm: float = Field(default=30.0, gt=0.0)
    collision_force_threshold_n: float = Field(default=40.0, gt=0.0)
    max_target_distance_m: float = Field(default=0.15, gt=0.0)
    state_rate_hz: float = Field(default=100.0, gt=0.0, le=1000.0)
    reachability_timeout_s: float = Field(default=2.0, gt=0.0)
    #: how long :meth:`FrankyArm.stop` blends the tracker's torque into franky's damping-only stop (s)
    stop_ramp_s: float = Field(default=0.02, gt=0.0, le=1.0)
    #: the joint damping that brings the arm to rest in that stop, shoulder to wrist (N m s / rad); franky's
    #: default (14 on every joint) lets an arm moving at 4 cm/s run on for centimetres
    stop_damping_nms_per_rad: tuple[float, float, float, float, float, float, float] = (
        150.0,
        150.0,
        150.0,
        150.0,
        40.0,
        40.0,
        20.0,
    )


def _check_pose(T: FloatArray, what: str) -> FloatArray:
    M = np.asarray(T, dtype=np.float64)
    if M.shape != (4, 4) or not np.all(np.isfinite(M)):
        raise ConfigurationError(f"{what}: expected a finite 4x4 homogeneous pose, got shape {M.shape}")
    R = M[:3, :3]
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-4) or np.linalg.det(R) < 0:
        raise ConfigurationError(f"{what}: the rotation block is not a rotation matrix")
    return M


class FrankyArm(Arm):
    """A Franka Research 3 (or Panda) reached over FCI at ``settings.ip``."""

    def __init__(self, name: str, settings: FrankySettings | None = None, clock: Clock | None = None) -> None:
        super().__init__(name, clock)
        self.settings = settings or FrankySettings()
        self._robot: Any = None
        self._motion: Any = None
        self._lock = threading.RLock()
        self._error: str | None = None
        self._reaction_fired = threading.Event()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._seq = 0

    @classmethod
    def from_settings(cls, name: str, settings: dict[str, Any]) -> FrankyArm:
        """Build from a rig file's ``[devices.arm]`` table (validated; unknown fields are errors)."""
        try:
            cfg = FrankySettings.model_validate(settings)
        except ValidationError as err:
            from farm_core.rig.config import format_validation_error

            raise ConfigurationError(format_validation_error(f"devices.arm ({name}): ", err)) from err
        return cls(name, cfg)

    def _where(self) -> str:
        return f"arm '{self.name}' (Franka at {self.settings.ip})"

    # -- lifecycle ---------------------------------------------------------------------------------------
    def _unreachable(self, detail: str) -> DeviceError:
        return CommunicationError(
            f"{self._where()}: robot not reachable ({detail}): check the Ethernet cable to the Control unit (not "
            f"the arm base), that 'ping {self.settings.ip}' answers, the brakes are open and FCI is activated "
            "in Desk, and that no other program holds the FCI connection"
        )

    def _probe(self) -> None:
        s = self.settings
        try:
            with socket.create_connection((s.ip, FCI_COMMAND_PORT), timeout=s.reachability_timeout_s):
                pass
        except OSError as err:
            raise self._unreachable(f"TCP {s.ip}:{FCI_COMMAND_PORT}: {err}") from err

    def _connect(self) -> None:
        import franky

        s = self.settings
        self._probe()
        realtime = franky.RealtimeConfig.Enforce if s.realtime == "enforce" else franky.RealtimeConfig.Ignore
        try:
            robot = franky.Robot(
                s.ip,
                relative_dynamics_factor=s.relative_dynamics_factor,
                default_torque_threshold=s.collision_torque_threshold_nm,
                default_force_threshold=s.collision_force_threshold_n,
                realtime_config=realtime,
            )
        except franky.RealtimeException as err:
            raise DeviceError(
                f"{self._where()}: {err}: run on a PREEMPT_RT kernel with rtprio rights for this user, or set "
                "realtime = 'ignore' in the rig file (simulators only)"
            ) from err
        except franky.IncompatibleVersionException as err:
            raise DeviceError(
                f"{self._where()}: {err}: the robot's system version does not match libfranka in franky-control "
                "2.0.0; update the robot firmware or install a matching franky build"
            ) from err
        except franky.NetworkException as err:
            raise self._unreachable(str(err)) from err
        self._robot = robot
        self._error = None
        self._reaction_fired.clear()
        if robot.has_errors:
            log.warning("%s: robot reports errors on connect; call recover()", self.name)
            self._error = "the robot is in an error state (reflex or stop): call recover()"
        self._stop.clear()
        self._thread = threading.Thread(target=self._state_loop, name=f"franky-state-{self.name}", daemon=True)
        self._thread.start()

    def _disconnect(self) -> None:
        with contextlib.suppress(DeviceError):
            self.stop()
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        self._robot = None
        self._motion = None

    # -- state -----------------------------------------------------------------------------------------------
    def _poll_errors(self) -> None:
        import franky

        robot = self._robot
        if robot is None:
            return
        try:
            robot.poll_motion()
        except franky.ControlException as err:
            if "preempted" not in str(err).lower():
                self._set_error(f"motion aborted by the robot: {err}")
        if self._reaction_fired.is_set() and self._error is None:
            self._set_error(
                f"force/torque reaction: the external force exceeded {self.settings.force_limit_n:.1f} N and the "
                "arm was stopped; clear the contact, then recover()"
            )

    def _set_error(self, message: str) -> None:
        with self._lock:
            self._error = message
            self._motion = None
        log.error("%s: %s", self.name, message)

    def _read_state(self) -> ArmState:
        state = self._robot.state
        T = np.array(state.O_T_EE.matrix, dtype=np.float64)
        wrench = np.array(state.O_F_ext_hat_K, dtype=np.float64).reshape(6)
        self._seq += 1
        return ArmState(t_ns=self.clock.now_ns(), T_base_ee=T, wrench_ee=wrench, error=self._error, seq=self._seq)

    def _state_loop(self) -> None:
        period = 1.0 / self.settings.state_rate_hz
        while not self._stop.wait(period):
            try:
                self._poll_errors()
                self._publish(self._read_state())
            except Exception as err:  # a lost connection: report it and stop publishing
                self._set_error(f"lost the connection to the robot ({err}): check the network, then reconnect")
                return

    @property
    def error(self) -> str | None:
        """The reflex/error message, or None when the arm accepts targets."""
        if self._robot is not None:
            self._poll_errors()
        return self._error

    def current_pose(self) -> FloatArray:
        """Current end-effector pose ``O_T_EE`` (4x4, base frame), read now."""
        self.require_connected()
        return np.array(self._robot.current_pose.end_effector_pose.matrix, dtype=np.float64)

    # -- motion ------------------------------------------------------------------------------------------
    def _start_tracking(self) -> Any:
        import franky

        s = self.settings
        motion = franky.CartesianImpedanceTrackingMotion(
            translational_stiffness=s.translational_stiffness, rotational_stiffness=s.rotational_stiffness
        )
        f = s.force_limit_n
        m = franky.Measure
        too_much = (
            (f < m.FORCE_X) | (-f > m.FORCE_X) | (f < m.FORCE_Y) | (-f > m.FORCE_Y) | (f < m.FORCE_Z) | (-f > m.FORCE_Z)
        )
        reaction = franky.TorqueReaction(too_much, franky.TorqueStopMotion())
        reaction.register_callback(lambda *_: self._reaction_fired.set())
        motion.add_reaction(reaction)
        motion.set_reference(franky.CartesianReference(target=self._robot.current_pose.end_effector_pose))
        try:
            self._robot.move(motion, asynchronous=True)
        except (franky.ControlException, franky.CommandException) as err:
            raise DeviceError(f"{self._where()}: cannot start Cartesian impedance tracking: {err}; recover()") from err
        return motion

    def send_target(self, T_base_ee: FloatArray) -> None:
        """Stream a new absolute end-effector target (4x4, base frame); it replaces the previous one.

        Raises :class:`SafetyError` while the arm is stopped by a reflex and when the target lies more than
        ``max_target_distance_m`` from the current position.
        """
        import franky

        self.require_connected()
        T = _check_pose(T_base_ee, f"{self._where()}: target")
        err = self.error
        if err is not None:
            raise SafetyError(f"{self._where()}: {err}")
        current = self.current_pose()
        dist = float(np.linalg.norm(T[:3, 3] - current[:3, 3]))
        if dist > self.settings.max_target_distance_m:
            raise SafetyError(
                f"{self._where()}: target is {dist:.3f} m from the current position (limit "
                f"{self.settings.max_target_distance_m:.3f} m): stream closer targets or move_to() first"
            )
        with self._lock:
            if self._motion is None or not self._robot.is_in_control:
                self._motion = self._start_tracking()
            self._motion.set_reference(franky.CartesianReference(target=franky.Affine(T)))

    def move_to(self, T_base_ee: FloatArray, timeout_s: float = 30.0) -> None:
        """Move to a pose with franky's trajectory generator (scaled by the relative dynamics factor)."""
        import franky

        self.require_connected()
        T = _check_pose(T_base_ee, f"{self._where()}: move_to")
        if self.error is not None:
            raise SafetyError(f"{self._where()}: {self.error}")
        self.stop()
        motion = franky.CartesianMotion(
            franky.Affine(T), relative_dynamics_factor=self.settings.relative_dynamics_factor
        )
        try:
            self._robot.move(motion, asynchronous=True)
            if not self._robot.join_motion(timeout_s):
                self._robot.stop()
                raise DeviceError(f"{self._where()}: move_to did not finish within {timeout_s:.1f} s")
        except franky.ControlException as err:
            self._set_error(f"move_to aborted by the robot: {err}")
            raise SafetyError(f"{self._where()}: move_to aborted: {err}; recover()") from err

    def stop(self) -> None:
        """Ramp the tracker down to a damping-only stop and wait until the arm rests (holds no target)."""
        import franky

        self.require_connected()
        robot = self._robot
        with self._lock:
            try:
                if robot.is_in_control and robot.current_control_signal_type == franky.ControlSignalType.Torques:
                    if self._motion is not None:
                        # the stop ramps the tracker's last torque down: aimed at where the arm is, that torque
                        # no longer pulls it on towards the last streamed target while it ramps
                        here = robot.current_pose.end_effector_pose
                        self._motion.set_reference(franky.CartesianReference(target=here))
                    stop = franky.TorqueStopMotion(
                        damping=np.asarray(self.settings.stop_damping_nms_per_rad, dtype=np.float64),
                        ramp_duration=self.settings.stop_ramp_s,
                    )
                    robot.move(stop, asynchronous=True)
                elif robot.is_in_control:
                    robot.stop()
                robot.join_motion(5.0)
            except franky.ControlException as err:
                if "preempted" not in str(err).lower():
                    self._set_error(f"stop: {err}")
            finally:
                self._motion = None

    def emergency_stop(self) -> None:
        """Stop (:meth:`stop`) and refuse every target until :meth:`recover`: ``send_target`` would
        otherwise start a new tracker on the next target a thread still streams."""
        # the flag alone (not _set_error, which drops the tracker that stop() first aims at the pose)
        self._error = "emergency stop: recover() to move again"
        self.stop()

    def recover(self) -> None:
        """Run the robot's automatic error recovery and accept targets again."""
        self.require_connected()
        try:
            ok = bool(self._robot.recover_from_errors())
        except Exception as err:
            raise DeviceError(f"{self._where()}: error recovery failed: {err}") from err
        if not ok:
            raise DeviceError(f"{self._where()}: error recovery failed: unlock the brakes / release the stop button")
        with self._lock:
            self._error = None
            self._motion = None
            self._reaction_fired.clear()
