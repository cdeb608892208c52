"""SimWorld: the MuJoCo twin of the FARM rig, its clock, its commands, its sensors, and how it is stepped.

Public API (stable; later changes stay backward compatible)
-----------------------------------------------------------
Construction and time::

    world = SimWorld(WorldConfig(seed=0), fragments=[...])   # fragments: sim.models.SceneFragment
    world.reset(seed)            # physics to the home state; reset hooks randomise the scene with world.rng
    world.now_ns()               # sim clock (int ns); monotonic across resets; the Clock of every sim device
    world.time_s                 # seconds since the last reset (MuJoCo data.time)
    world.timestep_s             # fixed physics step (default 0.002 s)
    world.step(n=1, publish=True)      # n physics steps (hooks run each step; due devices publish)
    world.step_for(dt_s, publish=True) # step until dt_s more sim time passed (synchronous, deterministic);
                                       # publish=False: physics only, device samples go stale
    world.start_realtime(rate=1.0) / world.stop_realtime() / world.realtime   # paced background thread
    world.set_realtime_autostart(rate)  # first connected device starts real time, last disconnect stops it
    world.close()                # stop the thread, free the renderers

Commands (thread-safe; applied from the next physics step)::

    world.set_ee_target(T_world_ee)          # 4x4; the arm (mocap + soft weld) moves toward it, speed-limited
    world.ee_target() -> 4x4                 # the current commanded target
    world.set_gripper_goal_ticks(ticks)      # XL430 goal position, 0 (open) .. config.ticks_max (closed); the
                                             # actuator set point follows it at the profile velocity
    world.set_gripper_torque(enabled)        # off: the actuator is inactive and the springs open the fingers
    world.emergency_stop()                   # torque off + arm set point held; lock-free, any thread

State (thread-safe reads)::

    world.ee_pose() -> 4x4 T_world_ee        # actual gripper (TCP) pose
    world.ee_wrench() -> (6,)                # external force (N) and torque (N m, about the TCP), world frame
    world.finger_gap_m() -> float            # true gap between the gel surface and the dummy pad
    world.gripper_present_ticks() -> int, world.gripper_goal_ticks() -> int, world.gripper_torque_enabled
    world.gripper_profile_ticks() -> int     # the profile generator's set point on its way to the goal
    world.gripper_load() -> float            # XL430 units (0.1 % of max force), positive closing
    world.true_width_map -> WidthMap         # the exact ticks<->width map of the simulated mechanism
    world.pad_force_n() -> (3,)              # contact force on the gel pad, sensor frame, fz < 0 pressing
    world.gel_contact() -> GelContact        # dense 3x24x32 grid, 240x320 depth + shear (renders gel depth)
    world.gel_rotation() -> 3x3              # R_world_sensor of the gel frame
    world.render_wrist(width, height) -> HxWx3 uint8 RGB;  world.camera_intrinsics(width, height)
    world.aruco_width_config(width, height) -> farm_core.calibration.aruco_width.ArucoWidthConfig
    world.body_pose(name) -> 4x4;  world.set_free_body_pose(name, T_world_body)   # task helpers

Hooks (task logic)::

    h = world.add_pre_step_hook(fn)          # fn(world) before every physics step
    h = world.add_post_step_hook(fn)         # fn(world) after every physics step
    h = world.add_reset_hook(fn)             # fn(world, rng) at the end of reset(), before mj_forward
    world.remove_hook(h)
    world.add_publisher(rate_hz, fn, name)   # fn(t_ns) when its period has elapsed (used by the devices)

Frames and numbers: world = robot base = tracker frame (z up, table top z = 0); home TCP at (0.45, 0, 0.25)
with the fingers pointing down. Gripper/TCP frame: +z along the fingers, +x from the right finger to the
left (gel) finger. Gel sensor frame: x = image columns (toward the fingertip), y = image rows, z out of the
gel. Width 0.088 m open at 0 ticks .. 0 m at 4095 ticks (``true_width_map``). Names of bodies, geoms and
cameras are the constants of :mod:`sim.models.umi`.

``world.model`` / ``world.data`` are the raw MuJoCo objects; hold ``world.lock`` while touching them from
another thread than the one stepping. Hooks and publishers run on the stepping thread with the lock held.

Rendering: a GL context can be current on one thread at a time, so the world renders only under its lock
and releases the context after each render; devices render inside their publishers on the stepping thread
(the real-time thread in real-time mode). Other threads should read the devices rather than render.

SimWorld is the thread-safe front of parts with one job each: :mod:`sim.world_config` (its settings),
:mod:`sim.arm_motion` (the arm's set point), :mod:`sim.gripper_motor` (the XL430), :mod:`sim.contact_loads`
(wrench and pad force), :mod:`sim.gel_sensor` (the gel contact), :mod:`sim.wrist_camera`,
:mod:`sim.render_pool`, :mod:`sim.step_hooks` (hooks and publishers) and :mod:`sim.realtime`.
"""

from __future__ import annotations

import threading
from collections import deque
from collections.abc import Sequence

import mujoco
import numpy as np
import numpy.typing as npt

from farm_core.calibration.aruco_width import ArucoWidthConfig
from farm_core.calibration.width_map import WidthMap
from farm_core.errors import DeviceError
from sim.arm_motion import ArmMotion, checked_pose
from sim.contact import GelContact
from sim.contact_loads import ContactLoads
from sim.gel_sensor import GelSensor
from sim.gripper_motor import GripperMotor
from sim.models import umi
from sim.models.umi import SceneFragment, build_model
from sim.pose_math import Mat4, mat4, quat_from_mat
from sim.realtime import RealtimeStepper
from sim.render_pool import RenderPool
from sim.step_hooks import HookHandle, Publisher, ResetHook, StepHook, StepHooks
from sim.world_config import WorldConfig
from sim.wrist_camera import WristCamera


class SimWorld:
    """The MuJoCo model and data of the rig plus its clock, commands, hooks and device publishers."""

    def __init__(self, config: WorldConfig | None = None, fragments: Sequence[SceneFragment] = ()) -> None:
        self.config = config or WorldConfig()
        cfg = self.config
        self.model: mujoco.MjModel = build_model(cfg.model, fragments)
        self.data: mujoco.MjData = mujoco.MjData(self.model)
        self.lock = threading.RLock()
        self.rng: np.random.Generator = np.random.default_rng(cfg.seed)
        m = self.model
        self._timestep_ns = round(m.opt.timestep * 1e9)
        self._base_ns = 0
        self._steps = 0
        self._gripper_body = m.body(umi.GRIPPER_BODY).id
        self._free_qadr = int(m.jnt_qposadr[m.joint("gripper_free").id])
        self._contacts = ContactLoads(m, self.data)
        self.true_width_map = WidthMap(
            ticks_at_zero=float(cfg.ticks_max),
            ticks_per_m=-cfg.ticks_max / cfg.model.max_width_m,
            min_width_m=0.0,
            max_width_m=cfg.model.max_width_m,
        )
        home = np.asarray(cfg.home_ee_pose, dtype=np.float64).reshape(4, 4)
        mocap_id = int(m.body_mocapid[m.body(umi.MOCAP_BODY).id])
        self._arm = ArmMotion(mocap_id, home, cfg.arm_max_speed_mps, cfg.arm_max_angular_speed_rps)
        self._gripper = GripperMotor(
            m, self.data, cfg.model, cfg.ticks_max, cfg.gripper_profile_velocity_ticks_s * self.timestep_s
        )
        self._hooks = StepHooks()
        self._renders = RenderPool(m)
        self._wrist = WristCamera(self._renders, self.data, self.lock, cfg.model)
        self._gel = GelSensor(
            self.data, self.lock, self._contacts, self._renders, cfg.gel_depth_shape, cfg.model.pad_thickness_m, cfg.gel
        )
        self._realtime = RealtimeStepper(self._step_chunk, self.now_ns, self._timestep_ns, cfg.realtime_max_lag_s)
        self.reset(cfg.seed)

    # ------------------------------------------------------------------ time and stepping
    @property
    def timestep_s(self) -> float:
        """The fixed physics step in seconds."""
        return float(self.model.opt.timestep)

    @property
    def time_s(self) -> float:
        """Sim seconds since the last reset."""
        return float(self.data.time)

    def now_ns(self) -> int:
        """Sim clock in ns: integer steps times the timestep, monotonic across resets (a farm_core Clock)."""
        return self._base_ns + self._steps * self._timestep_ns

    def reset(self, seed: int | None = None) -> None:
        """Home state: gripper at ``home_ee_pose``, open, torque on; reseeds ``rng``; runs reset hooks.

        The clock keeps running (``now_ns`` never goes back); ``time_s`` restarts at 0.
        """
        with self.lock:
            m, d = self.model, self.data
            self._base_ns = self.now_ns()
            self._steps = 0
            self.rng = np.random.default_rng(self.config.seed if seed is None else seed)
            mujoco.mj_resetData(m, d)
            home = np.asarray(self.config.home_ee_pose, dtype=np.float64).reshape(4, 4)
            d.qpos[self._free_qadr : self._free_qadr + 3] = home[:3, 3]
            d.qpos[self._free_qadr + 3 : self._free_qadr + 7] = quat_from_mat(home[:3, :3])
            self._arm.reset(d, home)
            self._gripper.reset()
            for fn in list(self._hooks.reset.values()):
                fn(self, self.rng)
            mujoco.mj_forward(m, d)
            self._hooks.restart_publishers(self.now_ns())

    def step(self, n: int = 1, publish: bool = True) -> None:
        """Advance ``n`` physics steps on the calling thread (not while the real-time thread runs).

        ``publish=False`` runs physics and hooks but lets no device publish (their samples go stale).
        """
        rt_thread = self._realtime.thread
        if rt_thread is not None and threading.current_thread() is not rt_thread:
            raise DeviceError("the simulated world is running in real time: call stop_realtime() before step()")
        with self.lock:
            self._step_locked(n, publish)

    def step_for(self, dt_s: float, publish: bool = True) -> None:
        """Advance at least ``dt_s`` of sim time (rounded up to whole steps); see :meth:`step`."""
        n = max(0, int(np.ceil(dt_s * 1e9 / self._timestep_ns - 1e-9)))
        self.step(n, publish)

    def _step_chunk(self, n: int) -> None:
        """``n`` steps that publish, under the lock (the real-time thread's step)."""
        with self.lock:
            self._step_locked(n)

    def _step_locked(self, n: int, publish: bool = True) -> None:
        m, d = self.model, self.data
        pre, post = self._hooks.pre, self._hooks.post
        remaining = n
        while remaining > 0:
            moving = self._arm.advance(d, self.timestep_s)
            profiling = self._gripper.advance_profile()
            if pre or post or moving or profiling:
                batch = 1
            else:
                # no per-step Python work: run until the next publisher is due in one call
                due = self._hooks.next_due_ns() if publish else None
                batch = remaining
                if due is not None:
                    batch = max(1, min(remaining, -(-(due - self.now_ns()) // self._timestep_ns)))
            for fn in list(pre.values()):
                fn(self)
            mujoco.mj_step(m, d, batch)
            self._steps += batch
            remaining -= batch
            for fn in list(post.values()):
                fn(self)
            if publish:
                self._hooks.run_publishers(self.now_ns())

    # ------------------------------------------------------------------ real time
    @property
    def realtime(self) -> bool:
        """True while the real-time thread steps the world."""
        return self._realtime.thread is not None

    @property
    def realtime_overruns(self) -> int:
        """How often the real-time thread fell more than ``realtime_max_lag_s`` behind and dropped the lag."""
        return self._realtime.overruns

    def start_realtime(self, rate: float = 1.0) -> None:
        """Step physics on a background thread paced to the wall clock (``rate`` x real time); idempotent.

        Publishers (devices) run and render on that thread. If the thread falls more than
        ``realtime_max_lag_s`` behind, it drops the lag (counted in ``realtime_overruns``).
        """
        self._realtime.start(rate)

    def stop_realtime(self) -> None:
        """Stop the real-time thread (idempotent); re-raises an exception the thread died with."""
        self._realtime.stop()

    def set_realtime_autostart(self, rate: float | None) -> None:
        """With a rate, the first :meth:`device_connected` starts real time and the last disconnect stops it."""
        self._realtime.set_autostart(rate)

    def device_connected(self) -> None:
        """Called by a sim device on connect (counts devices for the real-time autostart)."""
        self._realtime.device_connected()

    def device_disconnected(self) -> None:
        """Called by a sim device on disconnect."""
        self._realtime.device_disconnected()

    def close(self) -> None:
        """Stop the real-time thread and free the renderers (they are re-made on the next render)."""
        self.stop_realtime()
        with self.lock:
            self._renders.close()

    # ------------------------------------------------------------------ hooks and publishers
    def add_pre_step_hook(self, fn: StepHook) -> HookHandle:
        """Call ``fn(world)`` before every physics step (on the stepping thread)."""
        with self.lock:
            return self._hooks.add("pre", fn)

    def add_post_step_hook(self, fn: StepHook) -> HookHandle:
        """Call ``fn(world)`` after every physics step."""
        with self.lock:
            return self._hooks.add("post", fn)

    def add_reset_hook(self, fn: ResetHook) -> HookHandle:
        """Call ``fn(world, rng)`` in :meth:`reset` after the home state is set, before ``mj_forward``."""
        with self.lock:
            return self._hooks.add("reset", fn)

    def log_publications(self, maxlen: int = 100_000) -> deque[tuple[str, int, int]]:
        """From now on, keep ``(publisher name, sim ns, host monotonic ns)`` of the latest ``maxlen``
        publications: when each sample was made on the host (its publisher had returned), for benchmarks
        that measure from capture. Idempotent: the same log is returned."""
        with self.lock:
            return self._hooks.log_publications(maxlen)

    def add_publisher(self, rate_hz: float, fn: Publisher, name: str = "publisher") -> HookHandle:
        """Call ``fn(t_ns)`` after the first step and then every ``1/rate_hz`` of sim time."""
        with self.lock:
            return self._hooks.add_publisher(rate_hz, fn, name, self.now_ns())

    def remove_hook(self, handle: HookHandle) -> None:
        """Remove a hook or publisher; unknown handles are ignored."""
        with self.lock:
            self._hooks.remove(handle)

    # ------------------------------------------------------------------ arm
    def set_ee_target(self, T_world_ee: npt.ArrayLike) -> None:
        """Set the end-effector target pose (4x4, world = robot base frame)."""
        T = checked_pose(T_world_ee)
        with self.lock:
            self._arm.set_target(T)

    def ee_target(self) -> Mat4:
        """The commanded end-effector target (4x4)."""
        with self.lock:
            return self._arm.target()

    def ee_pose(self) -> Mat4:
        """Actual pose of the gripper (TCP) frame in the world, 4x4."""
        with self.lock:
            d = self.data
            return mat4(d.xpos[self._gripper_body], d.xmat[self._gripper_body])

    def body_pose(self, name: str) -> Mat4:
        """Pose of body ``name`` in the world, 4x4."""
        with self.lock:
            bid = self.model.body(name).id
            return mat4(self.data.xpos[bid], self.data.xmat[bid])

    def set_free_body_pose(self, name: str, T_world_body: npt.ArrayLike, zero_velocity: bool = True) -> None:
        """Place a body with a free joint at ``T_world_body`` (call mj_forward or step afterwards)."""
        with self.lock:
            m, d = self.model, self.data
            bid = m.body(name).id
            jadr = int(m.body_jntadr[bid])
            if jadr < 0 or m.jnt_type[jadr] != mujoco.mjtJoint.mjJNT_FREE:
                raise ValueError(f"body '{name}' has no free joint")
            T = np.asarray(T_world_body, dtype=np.float64)
            qadr, vadr = int(m.jnt_qposadr[jadr]), int(m.jnt_dofadr[jadr])
            d.qpos[qadr : qadr + 3] = T[:3, 3]
            d.qpos[qadr + 3 : qadr + 7] = quat_from_mat(T[:3, :3])
            if zero_velocity:
                d.qvel[vadr : vadr + 6] = 0.0

    def ee_wrench(self, point_w: npt.ArrayLike | None = None) -> npt.NDArray[np.float64]:
        """External wrench (6,) on the gripper from contacts, world frame: force (fx, fy, fz) in N and torque
        (tx, ty, tz) in N m about ``point_w`` (world position (3,) in m; default the TCP)."""
        return self.contact_loads(point_w)[1]

    def contact_loads(
        self, point_w: npt.ArrayLike | None = None
    ) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
        """(:meth:`pad_force_n`, :meth:`ee_wrench` about ``point_w``) of this step from one pass over the
        contacts: the pad force (3,) in the sensor frame (fz < 0 pressing) and the external wrench (6,) on
        the gripper in the world frame (N, N m). A task hook that needs both every physics step calls this."""
        with self.lock:
            return self._contacts.loads(point_w)

    # ------------------------------------------------------------------ gripper
    def set_gripper_goal_ticks(self, ticks: int) -> None:
        """XL430 goal position; clamped to 0 (open) .. ``ticks_max`` (closed).

        The actuator's set point follows it at ``config.gripper_profile_velocity_ticks_s`` from the next
        physics step on (at once with a profile velocity of 0).
        """
        with self.lock:
            self._gripper.set_goal_ticks(ticks)

    def gripper_goal_ticks(self) -> int:
        """The last goal position in ticks (the Goal Position register)."""
        return self._gripper.goal_ticks

    def gripper_profile_ticks(self) -> int:
        """Where the profile generator's set point is now, in ticks (the goal once the profile has arrived)."""
        return self._gripper.profile_ticks

    def emergency_stop(self) -> None:
        """Gripper torque off and the arm's set point held where it is, without waiting for the step lock.

        The real-time thread can hold the lock for a whole render under load; flipping the actuator-disable
        bit and raising a flag need no lock, and the next physics step (at most one timestep later) applies
        both. Safe from any thread.
        """
        self._gripper.set_torque(False)
        self._arm.hold()

    def set_gripper_torque(self, enabled: bool) -> None:
        """Torque on: the position actuator holds the goal; off: it exerts nothing and the springs open."""
        with self.lock:
            self._gripper.set_torque(enabled)

    @property
    def gripper_torque_enabled(self) -> bool:
        """True while the gripper actuator's group is enabled (torque on)."""
        return self._gripper.torque_enabled

    def gripper_present_ticks(self) -> int:
        """Motor position in ticks, from the driven (left) finger joint."""
        with self.lock:
            return self._gripper.present_ticks()

    def gripper_load(self) -> float:
        """Motor load in XL430 units (0.1 % of the force cap), positive when closing; 0 with torque off."""
        with self.lock:
            return self._gripper.load()

    def finger_gap_m(self) -> float:
        """True gap between the gel surface and the dummy pad (m)."""
        with self.lock:
            return self._gripper.finger_gap_m()

    # ------------------------------------------------------------------ gel pad
    def gel_rotation(self) -> npt.NDArray[np.float64]:
        """R_world_sensor 3x3 of the gel sensor frame (x image columns, y image rows, z out of the gel)."""
        return self._gel.rotation()

    def pad_force_n(self) -> npt.NDArray[np.float64]:
        """Total contact force (3,) on the gel pad this step, sensor frame, FEATS sign (fz < 0 pressing)."""
        with self.lock:
            return self._contacts.pad_force_n()

    def gel_contact(self) -> GelContact:
        """The pad's contact state: MuJoCo's pad force pressed into the gel model (:mod:`sim.gel_model`).

        Renders the gel depth camera (orthographic, looking out through the gel, gripper geoms hidden) on
        the calling thread to get the object's shape in front of the gel (only while something touches
        the pad). ``depth_m`` 240x320 float32
        indentation, ``shear_m`` 240x320x2 gel displacement (or None without shear), ``grid_n`` 3x24x32
        with sums equal to :meth:`pad_force_n` (if no surface is within reach of the gel, the force goes
        to the cells under MuJoCo's contact points).
        """
        return self._gel.contact()

    # ------------------------------------------------------------------ wrist camera
    def render_wrist(self, width: int = 848, height: int = 480) -> npt.NDArray[np.uint8]:
        """Wrist camera image HxWx3 uint8 RGB on the calling thread.

        Rendered at the D405's native aspect ratio with ``height`` rows and resized to ``width`` (like
        resizing a full 848x480 frame), so every size shows the same field of view.
        """
        return self._wrist.render(width, height)

    def aruco_width_config(self, width: int = 848, height: int = 480) -> ArucoWidthConfig:
        """The ArUco grip-width measurement set-up for :meth:`render_wrist` images of this size."""
        return self._wrist.aruco_width_config(width, height)

    def camera_intrinsics(self, width: int = 848, height: int = 480) -> tuple[float, float, float, float]:
        """(fx, fy, cx, cy) in pixels of :meth:`render_wrist` images of this size."""
        return self._wrist.intrinsics(width, height)
