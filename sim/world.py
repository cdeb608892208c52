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
"""

from __future__ import annotations

import contextlib
import logging
import os
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import cv2
import mujoco
import numpy as np
import numpy.typing as npt

from farm_core.calibration.aruco_width import ArucoWidthConfig, CameraIntrinsics
from farm_core.calibration.width_map import WidthMap
from farm_core.errors import ConfigurationError, DeviceError
from sim.contact import GelContact
from sim.gel_model import GelModelConfig, gel_contact_from_height
from sim.gel_pad import (
    CELL_SIZE_M,
    FIELD_HEIGHT_M,
    FIELD_WIDTH_M,
    GRID_COLS,
    GRID_ROWS,
    IMAGE_COLS,
    IMAGE_ROWS,
    grid_from_depth,
)
from sim.models import umi
from sim.models.umi import GripperModelConfig, SceneFragment, build_model

log = logging.getLogger(__name__)

Mat4 = npt.NDArray[np.float64]
StepHook = Callable[["SimWorld"], None]
ResetHook = Callable[["SimWorld", np.random.Generator], None]
Publisher = Callable[[int], None]
_ELLIPTIC = int(mujoco.mjtCone.mjCONE_ELLIPTIC)


#: Profile Velocity of the simulated XL430 (motor ticks per second): the finger gap moves at 0.18 m/s on the
#: 4095-tick, 0.088 m stroke (the full stroke in about 0.5 s), the speed the tasks and experts were tuned with
#: (about 8376 ticks/s = 123 rev/min = 536 units of the register's 0.229 rev/min).
XL430_PROFILE_VELOCITY_TICKS_S = 4095 / 0.088 * 0.18


def _home_pose() -> tuple[tuple[float, ...], ...]:
    return ((0.0, 1.0, 0.0, 0.45), (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, -1.0, 0.25), (0.0, 0.0, 0.0, 1.0))


@dataclass(frozen=True)
class WorldConfig:
    """Settings of the simulated world.

    ``home_ee_pose``: gripper pose after reset (default 0.45 m in front of the base, 0.25 m above the
    table, fingers pointing down). ``arm_max_speed_mps`` / ``arm_max_angular_speed_rps`` limit how fast the
    impedance set point follows a target (the arm's motion generator). ``gel_depth_shape``: resolution of
    the gel depth render (a multiple of 24x32). ``gel``: the elastic gel model that turns MuJoCo's pad contact
    into indentation, shear displacement and the ground-truth grid (:mod:`sim.gel_model`).
    ``gripper_profile_velocity_ticks_s``: the XL430's Profile Velocity in ticks/s: the actuator's set point
    moves toward a new goal position at most this fast, as the motor's profile generator does; 0 means no
    profile (the set point jumps to the goal and only the actuator's own dynamics limit the speed).
    """

    model: GripperModelConfig = field(default_factory=GripperModelConfig)
    seed: int = 0
    ticks_max: int = 4095
    home_ee_pose: tuple[tuple[float, ...], ...] = field(default_factory=_home_pose)
    arm_max_speed_mps: float = 0.5
    arm_max_angular_speed_rps: float = 2.5
    gel_depth_shape: tuple[int, int] = (48, 64)
    gel: GelModelConfig = field(default_factory=GelModelConfig)
    realtime_max_lag_s: float = 0.25
    gripper_profile_velocity_ticks_s: float = XL430_PROFILE_VELOCITY_TICKS_S

    def __post_init__(self) -> None:
        v = self.gripper_profile_velocity_ticks_s
        if not v >= 0.0:
            raise ConfigurationError(f"WorldConfig.gripper_profile_velocity_ticks_s must be >= 0 (0: none), got {v}")


@dataclass
class _Publisher:
    name: str
    period_ns: int
    next_ns: int
    fn: Publisher
    started: bool = False


@dataclass(frozen=True)
class HookHandle:
    """Returned by the ``add_*`` methods; pass to :meth:`SimWorld.remove_hook`."""

    kind: str
    ident: int


def _release_gl() -> None:
    """Detach the calling thread from its current GL context (EGL), so another thread may use it next."""
    try:
        from mujoco import egl  # only the EGL backend needs (and offers) this
        from OpenGL import EGL
    except Exception:  # other backends: nothing to release
        return
    if getattr(egl, "EGL_DISPLAY", None) is not None:
        EGL.eglMakeCurrent(egl.EGL_DISPLAY, EGL.EGL_NO_SURFACE, EGL.EGL_NO_SURFACE, EGL.EGL_NO_CONTEXT)


class _RenderPool:
    """The world's MuJoCo renderers, by (width, height, depth).

    A GL context can be current on one thread only, so every render runs under the world lock and
    releases the context afterwards (:func:`_release_gl`): any thread that steps the world may render.
    """

    def __init__(self, model: mujoco.MjModel) -> None:
        self._model = model
        self._pool: dict[tuple[int, int, bool], mujoco.Renderer] = {}
        self._egl = os.environ.get("MUJOCO_GL", "").lower() == "egl"

    def render(
        self, width: int, height: int, depth: bool, data: mujoco.MjData, camera: int | str, opt: mujoco.MjvOption
    ) -> npt.NDArray[Any]:
        key = (width, height, depth)
        r = self._pool.get(key)
        try:
            if r is None:
                r = mujoco.Renderer(self._model, height=height, width=width)
                if depth:
                    r.enable_depth_rendering()
                    r.scene.flags[mujoco.mjtRndFlag.mjRND_SKYBOX] = 0
                self._pool[key] = r
            r.update_scene(data, camera=camera, scene_option=opt)
            return np.asarray(r.render())
        finally:
            if self._egl:
                _release_gl()

    def close(self) -> None:
        pool, self._pool = self._pool, {}
        for r in pool.values():
            with contextlib.suppress(Exception):
                r.close()


def _mat4(pos: npt.ArrayLike, rot: npt.ArrayLike) -> Mat4:
    T = np.eye(4)
    T[:3, :3] = np.asarray(rot, dtype=np.float64).reshape(3, 3)
    T[:3, 3] = np.asarray(pos, dtype=np.float64).reshape(3)
    return T


def torque_magnitude_nm(wrench: npt.NDArray[np.float64]) -> float:
    """|torque| (N m) of a wrench (6,) = (force, torque); written out, cheaper than np.linalg.norm for 3."""
    return float(np.sqrt(wrench[3] * wrench[3] + wrench[4] * wrench[4] + wrench[5] * wrench[5]))


def _mat_from_quat(quat: npt.ArrayLike) -> npt.NDArray[np.float64]:
    """3x3 rotation matrix of a wxyz quaternion."""
    R = np.zeros(9)
    mujoco.mju_quat2Mat(R, np.asarray(quat, dtype=np.float64))
    return R.reshape(3, 3)


def _quat_from_mat(R: npt.ArrayLike) -> npt.NDArray[np.float64]:
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, np.asarray(R, dtype=np.float64).reshape(9))
    return q


class SimWorld:
    """The MuJoCo model and data of the rig plus its clock, commands, hooks and device publishers."""

    def __init__(self, config: WorldConfig | None = None, fragments: Sequence[SceneFragment] = ()) -> None:
        self.config = config or WorldConfig()
        cfg = self.config
        rows, cols = cfg.gel_depth_shape
        if rows % GRID_ROWS or cols % GRID_COLS:
            raise ValueError(f"gel_depth_shape {cfg.gel_depth_shape} must be a multiple of {GRID_ROWS}x{GRID_COLS}")
        self.model: mujoco.MjModel = build_model(cfg.model, fragments)
        self.data: mujoco.MjData = mujoco.MjData(self.model)
        self.lock = threading.RLock()
        self.rng: np.random.Generator = np.random.default_rng(cfg.seed)
        m = self.model
        self._timestep_ns = round(m.opt.timestep * 1e9)
        self._base_ns = 0
        self._steps = 0
        self._gripper_body = m.body(umi.GRIPPER_BODY).id
        self._mocap_id = int(m.body_mocapid[m.body(umi.MOCAP_BODY).id])
        self._free_qadr = int(m.jnt_qposadr[m.joint("gripper_free").id])
        self._left_qadr = int(m.jnt_qposadr[m.joint(umi.LEFT_JOINT).id])
        self._right_qadr = int(m.jnt_qposadr[m.joint(umi.RIGHT_JOINT).id])
        self._act = m.actuator(umi.GRIPPER_ACTUATOR).id
        self._pad_geom = m.geom(umi.PAD_GEOM).id
        self._gel_site = m.site(umi.GEL_SITE).id
        self._gel_cam = m.camera(umi.GEL_CAMERA).id
        self._gripper_geom_set = frozenset(np.flatnonzero(self._subtree_geoms(self._gripper_body)).tolist())
        self._stroke_m = cfg.model.stroke_per_finger_m
        self.true_width_map = WidthMap(
            ticks_at_zero=float(cfg.ticks_max),
            ticks_per_m=-cfg.ticks_max / cfg.model.max_width_m,
            min_width_m=0.0,
            max_width_m=cfg.model.max_width_m,
        )
        self._target_T = np.asarray(cfg.home_ee_pose, dtype=np.float64).reshape(4, 4).copy()
        self._target_quat = _quat_from_mat(self._target_T[:3, :3])
        self._hold_requested = False
        self._mocap_at_target = True
        self._goal_ticks = 0
        self._profile_ticks = 0.0
        self._profile_step_ticks = cfg.gripper_profile_velocity_ticks_s * self.timestep_s
        self._hooks: dict[str, dict[int, Any]] = {"pre": {}, "post": {}, "reset": {}, "pub": {}}
        self._publishers: dict[int, _Publisher] = {}
        self._next_ident = 0
        self._renders = _RenderPool(m)
        self._wrist_opt = mujoco.MjvOption()
        self._wrist_opt.geomgroup[:] = 0
        for g in (0, 1, 2, umi.GRIPPER_GEOM_GROUP):
            self._wrist_opt.geomgroup[g] = 1
        self._gel_opt = mujoco.MjvOption()
        self._gel_opt.geomgroup[:] = 0
        for g in (0, 1, 2):
            self._gel_opt.geomgroup[g] = 1
        self._gel_opt.sitegroup[:] = 0
        self._wrist_opt.sitegroup[:] = 0
        self._rt_thread: threading.Thread | None = None
        self._rt_stop = threading.Event()
        self._rt_error: BaseException | None = None
        self.realtime_overruns = 0
        self._publication_log: deque[tuple[str, int, int]] | None = None
        self._auto_rt_rate: float | None = None
        self._n_devices = 0
        self._force_buf = np.zeros(6)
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
            q = _quat_from_mat(home[:3, :3])
            d.qpos[self._free_qadr : self._free_qadr + 3] = home[:3, 3]
            d.qpos[self._free_qadr + 3 : self._free_qadr + 7] = q
            d.mocap_pos[self._mocap_id] = home[:3, 3]
            d.mocap_quat[self._mocap_id] = q
            self._target_T = home.copy()
            self._target_quat = q.copy()
            self._mocap_at_target = True
            self._goal_ticks = 0
            self._profile_ticks = 0.0
            d.ctrl[self._act] = 0.0
            self._set_torque_locked(True)
            for fn in list(self._hooks["reset"].values()):
                fn(self, self.rng)
            mujoco.mj_forward(m, d)
            for p in self._publishers.values():
                p.next_ns = self.now_ns()
                p.started = False

    def step(self, n: int = 1, publish: bool = True) -> None:
        """Advance ``n`` physics steps on the calling thread (not while the real-time thread runs).

        ``publish=False`` runs physics and hooks but lets no device publish (their samples go stale).
        """
        if self._rt_thread is not None and threading.current_thread() is not self._rt_thread:
            raise DeviceError("the simulated world is running in real time: call stop_realtime() before step()")
        with self.lock:
            self._step_locked(n, publish)

    def step_for(self, dt_s: float, publish: bool = True) -> None:
        """Advance at least ``dt_s`` of sim time (rounded up to whole steps); see :meth:`step`."""
        n = max(0, int(np.ceil(dt_s * 1e9 / self._timestep_ns - 1e-9)))
        self.step(n, publish)

    def _step_locked(self, n: int, publish: bool = True) -> None:
        m, d = self.model, self.data
        pre, post = self._hooks["pre"], self._hooks["post"]
        remaining = n
        while remaining > 0:
            moving = self._advance_mocap()
            profiling = self._advance_gripper_profile()
            if pre or post or moving or profiling:
                batch = 1
            else:
                # no per-step Python work: run until the next publisher is due in one call
                due = min((p.next_ns for p in self._publishers.values()), default=None) if publish else None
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
                self._run_publishers()

    def _run_publishers(self) -> None:
        now = self.now_ns()
        for p in list(self._publishers.values()):
            if now >= p.next_ns:
                # keep a fixed cadence from the first sample; after a stall, restart it from now
                p.next_ns = p.next_ns + p.period_ns if p.started else now + p.period_ns
                if p.next_ns <= now:
                    p.next_ns = now + p.period_ns
                p.started = True
                p.fn(now)
                log = self._publication_log
                if log is not None:
                    log.append((p.name, now, time.monotonic_ns()))

    def _advance_mocap(self) -> bool:
        """Move the impedance set point (mocap) toward the target at bounded speed; True while moving."""
        d = self.data
        dt = self.timestep_s
        pos = d.mocap_pos[self._mocap_id]
        quat = d.mocap_quat[self._mocap_id]
        if self._hold_requested:
            # an emergency stop: the set point stops where it is (a held target, as franky's stop holds)
            self._hold_requested = False
            T = np.eye(4)
            T[:3, :3] = _mat_from_quat(quat)
            T[:3, 3] = pos
            self._target_T, self._target_quat = T, quat.copy()
            self._mocap_at_target = True
        if self._mocap_at_target:
            return False
        dp = self._target_T[:3, 3] - pos
        q_t = self._target_quat
        rotvec = np.zeros(3)
        mujoco.mju_subQuat(rotvec, q_t, quat)
        dist, ang = float(np.linalg.norm(dp)), float(np.linalg.norm(rotvec))
        if dist < 1e-9 and ang < 1e-9:
            self._mocap_at_target = True
            return False
        max_d = self.config.arm_max_speed_mps * dt
        max_a = self.config.arm_max_angular_speed_rps * dt
        if dist > max_d:
            dp *= max_d / dist
        if ang > max_a:
            rotvec *= max_a / ang
        d.mocap_pos[self._mocap_id] = pos + dp
        if ang <= max_a:
            d.mocap_quat[self._mocap_id] = q_t
        else:
            q = quat.copy()
            mujoco.mju_quatIntegrate(q, rotvec, 1.0)
            d.mocap_quat[self._mocap_id] = q
        return True

    def _advance_gripper_profile(self) -> bool:
        """Move the gripper actuator's set point one step toward the goal at the profile velocity (the XL430's
        profile generator); True while it moves."""
        d = self._goal_ticks - self._profile_ticks
        if d == 0.0:
            return False
        step = self._profile_step_ticks
        self._profile_ticks += max(-step, min(step, d))
        self.data.ctrl[self._act] = round(self._profile_ticks) / self.config.ticks_max * self._stroke_m
        return True

    # ------------------------------------------------------------------ real time
    @property
    def realtime(self) -> bool:
        """True while the real-time thread steps the world."""
        return self._rt_thread is not None

    def start_realtime(self, rate: float = 1.0) -> None:
        """Step physics on a background thread paced to the wall clock (``rate`` x real time); idempotent.

        Publishers (devices) run and render on that thread. If the thread falls more than
        ``realtime_max_lag_s`` behind, it drops the lag (counted in ``realtime_overruns``).
        """
        if self._rt_thread is not None:
            return
        if rate <= 0:
            raise ValueError("rate must be > 0")
        self._rt_stop.clear()
        self._rt_error = None
        t = threading.Thread(target=self._rt_loop, args=(rate,), name="sim-realtime", daemon=True)
        self._rt_thread = t
        t.start()

    def stop_realtime(self) -> None:
        """Stop the real-time thread (idempotent); re-raises an exception the thread died with."""
        t = self._rt_thread
        if t is None:
            return
        self._rt_stop.set()
        t.join(timeout=10.0)
        self._rt_thread = None
        err, self._rt_error = self._rt_error, None
        if err is not None:
            raise DeviceError(f"the simulation thread failed: {err}") from err

    def _rt_loop(self, rate: float) -> None:
        chunk_ns = 10_000_000
        max_lag_ns = round(self.config.realtime_max_lag_s * 1e9)
        try:
            wall0 = time.perf_counter_ns()
            sim0 = self.now_ns()
            while not self._rt_stop.is_set():
                target = sim0 + round((time.perf_counter_ns() - wall0) * rate)
                now = self.now_ns()
                if target - now > max_lag_ns:
                    self.realtime_overruns += 1
                    wall0, sim0 = time.perf_counter_ns(), now
                    continue
                if now < target:
                    n = max(1, min(target - now, chunk_ns) // self._timestep_ns)
                    with self.lock:
                        self._step_locked(int(n))
                else:
                    time.sleep(min(0.002, (now - target) / 1e9 / rate))
        except BaseException as err:
            log.exception("simulation thread failed")
            self._rt_error = err

    def set_realtime_autostart(self, rate: float | None) -> None:
        """With a rate, the first :meth:`device_connected` starts real time and the last disconnect stops it."""
        self._auto_rt_rate = rate

    def device_connected(self) -> None:
        """Called by a sim device on connect (counts devices for the real-time autostart)."""
        self._n_devices += 1
        if self._auto_rt_rate is not None and self._n_devices == 1:
            self.start_realtime(self._auto_rt_rate)

    def device_disconnected(self) -> None:
        """Called by a sim device on disconnect."""
        self._n_devices = max(0, self._n_devices - 1)
        if self._auto_rt_rate is not None and self._n_devices == 0:
            self.stop_realtime()

    def close(self) -> None:
        """Stop the real-time thread and free the renderers (they are re-made on the next render)."""
        self.stop_realtime()
        with self.lock:
            self._renders.close()

    # ------------------------------------------------------------------ hooks and publishers
    def _add(self, kind: str, obj: Any) -> HookHandle:
        with self.lock:
            self._next_ident += 1
            self._hooks[kind][self._next_ident] = obj
            return HookHandle(kind, self._next_ident)

    def add_pre_step_hook(self, fn: StepHook) -> HookHandle:
        """Call ``fn(world)`` before every physics step (on the stepping thread)."""
        return self._add("pre", fn)

    def add_post_step_hook(self, fn: StepHook) -> HookHandle:
        """Call ``fn(world)`` after every physics step."""
        return self._add("post", fn)

    def add_reset_hook(self, fn: ResetHook) -> HookHandle:
        """Call ``fn(world, rng)`` in :meth:`reset` after the home state is set, before ``mj_forward``."""
        return self._add("reset", fn)

    def log_publications(self, maxlen: int = 100_000) -> deque[tuple[str, int, int]]:
        """From now on, keep ``(publisher name, sim ns, host monotonic ns)`` of the latest ``maxlen``
        publications: when each sample was made on the host (its publisher had returned), for benchmarks
        that measure from capture. Idempotent: the same log is returned."""
        with self.lock:
            if self._publication_log is None:
                self._publication_log = deque(maxlen=maxlen)
            return self._publication_log

    def add_publisher(self, rate_hz: float, fn: Publisher, name: str = "publisher") -> HookHandle:
        """Call ``fn(t_ns)`` after the first step and then every ``1/rate_hz`` of sim time."""
        with self.lock:
            self._next_ident += 1
            period = round(1e9 / rate_hz)
            self._publishers[self._next_ident] = _Publisher(name, period, self.now_ns(), fn)
            self._hooks["pub"][self._next_ident] = name
            return HookHandle("pub", self._next_ident)

    def remove_hook(self, handle: HookHandle) -> None:
        """Remove a hook or publisher; unknown handles are ignored."""
        with self.lock:
            self._hooks[handle.kind].pop(handle.ident, None)
            if handle.kind == "pub":
                self._publishers.pop(handle.ident, None)

    # ------------------------------------------------------------------ arm
    def set_ee_target(self, T_world_ee: npt.ArrayLike) -> None:
        """Set the end-effector target pose (4x4, world = robot base frame)."""
        T = np.asarray(T_world_ee, dtype=np.float64)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            raise ValueError(f"T_world_ee must be a finite 4x4 matrix, got shape {T.shape}")
        R = T[:3, :3]
        if abs(np.linalg.det(R) - 1.0) > 1e-3 or not np.allclose(R @ R.T, np.eye(3), atol=1e-3):
            raise ValueError("T_world_ee rotation is not orthonormal")
        with self.lock:
            self._target_T = T.copy()
            self._target_quat = _quat_from_mat(T[:3, :3])
            self._mocap_at_target = False

    def ee_target(self) -> Mat4:
        """The commanded end-effector target (4x4)."""
        with self.lock:
            return self._target_T.copy()

    def ee_pose(self) -> Mat4:
        """Actual pose of the gripper (TCP) frame in the world, 4x4."""
        with self.lock:
            d = self.data
            return _mat4(d.xpos[self._gripper_body], d.xmat[self._gripper_body])

    def body_pose(self, name: str) -> Mat4:
        """Pose of body ``name`` in the world, 4x4."""
        with self.lock:
            bid = self.model.body(name).id
            return _mat4(self.data.xpos[bid], self.data.xmat[bid])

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
            d.qpos[qadr + 3 : qadr + 7] = _quat_from_mat(T[:3, :3])
            if zero_velocity:
                d.qvel[vadr : vadr + 6] = 0.0

    def _subtree_geoms(self, body: int) -> npt.NDArray[np.bool_]:
        m = self.model
        in_tree = np.zeros(m.nbody, dtype=bool)
        for b in range(m.nbody):
            a = b
            while a > 0 and a != body:
                a = int(m.body_parentid[a])
            in_tree[b] = a == body
        return np.asarray(in_tree[m.geom_bodyid], dtype=bool)

    def _contact_forces_world(self, idx: npt.NDArray[np.intp], con: Any) -> npt.NDArray[np.float64]:
        """Forces (n, 3), world frame, that geom2 of each contact in ``idx`` receives from geom1 (``con``:
        the caller's view of ``data.contact``, taken once)."""
        d = self.data
        n = len(idx)
        local = np.zeros((n, 3))
        if int(self.model.opt.cone) == _ELLIPTIC:
            # elliptic cones: efc_force holds the contact-frame force (normal, tangent1, tangent2) directly
            adr = np.asarray(con.efc_address[idx], dtype=np.intp)
            dim = np.asarray(con.dim[idx])
            ok = adr >= 0
            efc = d.efc_force
            local[ok, 0] = efc[adr[ok]]
            tan = ok & (dim >= 3)
            local[tan, 1] = efc[adr[tan] + 1]
            local[tan, 2] = efc[adr[tan] + 2]
        else:
            for k, i in enumerate(idx):
                mujoco.mj_contactForce(self.model, d, int(i), self._force_buf)
                local[k] = self._force_buf[:3]
        frames = np.asarray(con.frame[idx], dtype=np.float64).reshape(n, 3, 3)
        return np.asarray(np.einsum("nij,ni->nj", frames, local), dtype=np.float64)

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
        # a loop over plain floats: with the few contacts a grasp has, each numpy call here costs more than
        # the arithmetic it does, and this runs every physics step
        with self.lock:
            d = self.data
            ncon = int(d.ncon)
            if ncon == 0:
                return np.zeros(3), np.zeros(6)
            con = d.contact  # each d.contact access builds a view: take it once
            g1s, g2s = con.geom1.tolist(), con.geom2.tolist()
            in_gripper, pad_geom = self._gripper_geom_set, self._pad_geom
            frames: list[list[float]] | None = None
            pos: list[list[float]] = []
            buf = self._force_buf
            m = self.model
            px = py = pz = 0.0  # pad force, world frame
            fx = fy = fz = tx = ty = tz = 0.0  # external wrench on the gripper, world frame
            ox = oy = oz = 0.0
            for i in range(ncon):
                g1, g2 = g1s[i], g2s[i]
                in1, in2 = g1 in in_gripper, g2 in in_gripper
                pad1, pad2 = g1 == pad_geom, g2 == pad_geom
                # the pad's contacts include those with the gripper's own geoms, which the wrench leaves out
                if in1 == in2 and not (pad1 or pad2):
                    continue
                if frames is None:
                    frames, pos = con.frame.tolist(), con.pos.tolist()
                    origin = d.xpos[self._gripper_body] if point_w is None else np.asarray(point_w, dtype=np.float64)
                    ox, oy, oz = (float(v) for v in origin)
                mujoco.mj_contactForce(m, d, i, buf)  # contact frame: normal, tangent 1, tangent 2
                n, t1, t2 = float(buf[0]), float(buf[1]), float(buf[2])
                fr = frames[i]
                # on geom2, from geom1, world frame (the frame's rows are the contact axes)
                wx = fr[0] * n + fr[3] * t1 + fr[6] * t2
                wy = fr[1] * n + fr[4] * t1 + fr[7] * t2
                wz = fr[2] * n + fr[5] * t1 + fr[8] * t2
                if pad1 or pad2:
                    sign = -1.0 if pad1 else 1.0
                    px, py, pz = px + sign * wx, py + sign * wy, pz + sign * wz
                if in1 != in2:
                    sign = -1.0 if in1 else 1.0
                    ex, ey, ez = sign * wx, sign * wy, sign * wz
                    rx, ry, rz = pos[i][0] - ox, pos[i][1] - oy, pos[i][2] - oz
                    fx, fy, fz = fx + ex, fy + ey, fz + ez
                    tx, ty, tz = tx + ry * ez - rz * ey, ty + rz * ex - rx * ez, tz + rx * ey - ry * ex
            pad = np.asarray(d.site_xmat[self._gel_site].reshape(3, 3).T @ np.array([px, py, pz]), dtype=np.float64)
            return pad, np.array([fx, fy, fz, tx, ty, tz])

    # ------------------------------------------------------------------ gripper
    def set_gripper_goal_ticks(self, ticks: int) -> None:
        """XL430 goal position; clamped to 0 (open) .. ``ticks_max`` (closed).

        The actuator's set point follows it at ``config.gripper_profile_velocity_ticks_s`` from the next
        physics step on (at once with a profile velocity of 0).
        """
        t = int(min(max(int(ticks), 0), self.config.ticks_max))
        with self.lock:
            self._goal_ticks = t
            if self._profile_step_ticks <= 0.0:
                self._profile_ticks = float(t)
                self.data.ctrl[self._act] = t / self.config.ticks_max * self._stroke_m

    def gripper_goal_ticks(self) -> int:
        """The last goal position in ticks (the Goal Position register)."""
        return self._goal_ticks

    def gripper_profile_ticks(self) -> int:
        """Where the profile generator's set point is now, in ticks (the goal once the profile has arrived)."""
        return round(self._profile_ticks)

    def emergency_stop(self) -> None:
        """Gripper torque off and the arm's set point held where it is, without waiting for the step lock.

        The real-time thread can hold the lock for a whole render under load; flipping the actuator-disable
        bit and raising a flag need no lock, and the next physics step (at most one timestep later) applies
        both. Safe from any thread.
        """
        self._set_torque_locked(False)
        self._hold_requested = True

    def set_gripper_torque(self, enabled: bool) -> None:
        """Torque on: the position actuator holds the goal; off: it exerts nothing and the springs open."""
        with self.lock:
            self._set_torque_locked(enabled)

    def _set_torque_locked(self, enabled: bool) -> None:
        bit = 1 << umi.GRIPPER_ACTUATOR_GROUP
        if enabled:
            self.model.opt.disableactuator &= ~bit
        else:
            self.model.opt.disableactuator |= bit

    @property
    def gripper_torque_enabled(self) -> bool:
        """True while the gripper actuator's group is enabled (torque on)."""
        return not self.model.opt.disableactuator & (1 << umi.GRIPPER_ACTUATOR_GROUP)

    def gripper_present_ticks(self) -> int:
        """Motor position in ticks, from the driven (left) finger joint."""
        with self.lock:
            q = float(self.data.qpos[self._left_qadr])
        return round(q / self._stroke_m * self.config.ticks_max)

    def gripper_load(self) -> float:
        """Motor load in XL430 units (0.1 % of the force cap), positive when closing; 0 with torque off."""
        with self.lock:
            if not self.gripper_torque_enabled:
                return 0.0
            f = float(self.data.actuator_force[self._act])
        return f / self.config.model.motor_force_max_n * 1000.0

    def finger_gap_m(self) -> float:
        """True gap between the gel surface and the dummy pad (m)."""
        with self.lock:
            d = self.data
            q = float(d.qpos[self._left_qadr]) + float(d.qpos[self._right_qadr])
        return self.config.model.max_width_m - q

    # ------------------------------------------------------------------ gel pad
    def gel_rotation(self) -> npt.NDArray[np.float64]:
        """R_world_sensor 3x3 of the gel sensor frame (x image columns, y image rows, z out of the gel)."""
        with self.lock:
            return np.asarray(self.data.site_xmat[self._gel_site].reshape(3, 3).copy(), dtype=np.float64)

    def _pad_contacts(self) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
        """(forces on the pad (n, 3), contact positions (n, 3)), world frame, of the contacts touching the pad."""
        d = self.data
        if d.ncon == 0:
            return np.zeros((0, 3)), np.zeros((0, 3))
        con = d.contact  # each d.contact access builds a view: take it once
        g1 = con.geom1
        idx = np.flatnonzero((g1 == self._pad_geom) | (con.geom2 == self._pad_geom))
        if len(idx) == 0:
            return np.zeros((0, 3)), np.zeros((0, 3))
        f = self._contact_forces_world(idx, con)
        f[g1[idx] == self._pad_geom] *= -1.0
        return f, np.array(con.pos[idx], dtype=np.float64).reshape(-1, 3)

    def pad_force_n(self) -> npt.NDArray[np.float64]:
        """Total contact force (3,) on the gel pad this step, sensor frame, FEATS sign (fz < 0 pressing)."""
        with self.lock:
            R = self.data.site_xmat[self._gel_site].reshape(3, 3)
            forces, _ = self._pad_contacts()
            return np.asarray(R.T @ forces.sum(axis=0), dtype=np.float64)

    def gel_contact(self) -> GelContact:
        """The pad's contact state: MuJoCo's pad force pressed into the gel model (:mod:`sim.gel_model`).

        Renders the gel depth camera (orthographic, looking out through the gel, gripper geoms hidden) on
        the calling thread to get the object's shape in front of the gel (only while something touches
        the pad). ``depth_m`` 240x320 float32
        indentation, ``shear_m`` 240x320x2 gel displacement (or None without shear), ``grid_n`` 3x24x32
        with sums equal to :meth:`pad_force_n` (if no surface is within reach of the gel, the force goes
        to the cells under MuJoCo's contact points).
        """
        with self.lock:
            force = self.pad_force_n()
            if not np.any(force):  # nothing touches the pad: no need to render
                return GelContact(
                    depth_m=np.zeros((IMAGE_ROWS, IMAGE_COLS), np.float32), grid_n=np.zeros((3, GRID_ROWS, GRID_COLS))
                )
            rows, cols = self.config.gel_depth_shape
            depth = self._renders.render(cols, rows, True, self.data, self._gel_cam, self._gel_opt)
            contacts = self._pad_contacts()
            R = self.data.site_xmat[self._gel_site].reshape(3, 3).copy()
            origin = self.data.site_xpos[self._gel_site].copy()
        height = (depth - self.config.model.pad_thickness_m).astype(np.float32)  # object above the gel plane
        contact = gel_contact_from_height(height, force, self.config.gel)
        if np.any(force) and not np.any(contact.grid_n):
            grid = self._grid_from_points(contacts, R, origin, force)
            contact = GelContact(depth_m=contact.depth_m, grid_n=grid, shear_m=contact.shear_m)
        return contact

    @staticmethod
    def _grid_from_points(
        contacts: tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]],
        R: npt.NDArray[np.float64],
        origin: npt.NDArray[np.float64],
        force: npt.NDArray[np.float64],
    ) -> npt.NDArray[np.float64]:
        """Fallback when nothing is visibly indented: put each contact's force in the cell under it."""
        weights = np.zeros((GRID_ROWS, GRID_COLS))
        for f, p in zip(*contacts, strict=True):
            ps = R.T @ (p - origin)
            col = int(np.clip((ps[0] + FIELD_WIDTH_M / 2) / CELL_SIZE_M, 0, GRID_COLS - 1))
            row = int(np.clip((ps[1] + FIELD_HEIGHT_M / 2) / CELL_SIZE_M, 0, GRID_ROWS - 1))
            weights[row, col] += abs(float((R.T @ f)[2])) + 1e-12
        return grid_from_depth(weights, force)

    # ------------------------------------------------------------------ wrist camera
    def _wrist_render_size(self, width: int, height: int) -> tuple[int, int]:
        mc = self.config.model
        return max(1, round(height * mc.native_width_px / mc.native_height_px)), height

    def render_wrist(self, width: int = 848, height: int = 480) -> npt.NDArray[np.uint8]:
        """Wrist camera image HxWx3 uint8 RGB on the calling thread.

        Rendered at the D405's native aspect ratio with ``height`` rows and resized to ``width`` (like
        resizing a full 848x480 frame), so every size shows the same field of view.
        """
        rw, rh = self._wrist_render_size(width, height)
        with self.lock:
            img = self._renders.render(rw, rh, False, self.data, umi.WRIST_CAMERA, self._wrist_opt)
        if (rw, rh) != (width, height):
            img = cv2.resize(img, (width, height), interpolation=cv2.INTER_AREA)
        return np.ascontiguousarray(img, dtype=np.uint8)

    def aruco_width_config(self, width: int = 848, height: int = 480) -> ArucoWidthConfig:
        """The ArUco grip-width measurement set-up for :meth:`render_wrist` images of this size."""
        mc = self.config.model
        return ArucoWidthConfig(
            intrinsics=CameraIntrinsics(*self.camera_intrinsics(width, height)),
            marker_size_m=mc.marker_size_m,
            width_offset_m=2.0 * mc.marker_offset_m,
            marker_ids=umi.ARUCO_IDS,
            dictionary=umi.ARUCO_DICT_NAME,
        )

    def camera_intrinsics(self, width: int = 848, height: int = 480) -> tuple[float, float, float, float]:
        """(fx, fy, cx, cy) in pixels of :meth:`render_wrist` images of this size."""
        rw, rh = self._wrist_render_size(width, height)
        fx, fy, _, _ = umi.camera_intrinsics(self.config.model.camera_fovy_deg, rw, rh)
        return fx * width / rw, fy, width / 2.0 - 0.5, height / 2.0 - 0.5
