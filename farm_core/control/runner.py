"""The policy runner: action chunks on a rig, with inference running concurrently.

Timing model (as diffusion_policy's and UMI's real-robot evaluation):

- the **policy tick** runs at ``policy_rate_hz`` (7 Hz). Each tick captures one observation step into the
  history, consumes the one action whose time slot contains the tick, and sends it: the pose (clamped by
  the :class:`~farm_core.control.safety.SafetyLimits`) to :meth:`Arm.send_target`, the gripper part to the
  :class:`~farm_core.control.dual_mode.DualModeController`;
- the **gripper loop** steps the controller once per tactile frame (25 Hz) with the force estimate of that
  frame; it never waits for the policy;
- **inference** of the next chunk runs on a worker thread (real-time mode) and starts early enough that a
  new chunk arrives before the current one runs out (the lead adapts to the measured inference time). A
  chunk predicted from the observation taken at ``t_obs`` gives action ``k`` the time
  ``t_obs + (k + first_action_offset_steps) * action_dt_s``; when it arrives, actions whose time has passed
  are dropped (never executed late) and the rest replace the previous schedule; at a tick, actions whose
  slot (``t +- dt/2``) has passed are dropped as well. A tick with no due action holds the last targets.

Two ways to run: :meth:`PolicyRunner.run_realtime` (threads, host time; hardware or a real-time simulation)
and :meth:`PolicyRunner.run_stepped` (single thread; an ``advance(dt_s)`` callback moves the simulation on,
inference is synchronous and its latency is simulated), for evaluation faster than real time. Both use
only the farm_core device interfaces and the rig's clock.
"""

from __future__ import annotations

import logging
import math
import os
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import cv2
import numpy as np
import numpy.typing as npt

from farm_core.clock import NS_PER_S, s_to_ns
from farm_core.control.dual_mode import DualModeController, Scheme
from farm_core.control.rotation import matrix_from_pose9, pose9_from_matrix
from farm_core.control.safety import SafetyLimits
from farm_core.datasets.schema import (
    ACTION_NAMES,
    FORCE_IMAGE,
    IMAGE,
    IMAGE_FEATURES,
    IMAGE_SIZE,
    POSE_NAMES,
    STATE,
    STATE_NAMES,
    TACTILE_IMAGE,
    Variant,
    check_variant,
)
from farm_core.devices.samples import ArmState, CameraFrame, GripperState, TactileFrame
from farm_core.errors import ConfigurationError, DataError, DeviceError, FarmError, SafetyError
from farm_core.rig.rig import Rig

log = logging.getLogger(__name__)

FloatArray = npt.NDArray[np.float64]


# -- the policy contract -------------------------------------------------------------------------------
@runtime_checkable
class ChunkPolicy(Protocol):
    """What the runner and the evaluation need from a policy.

    ``obs`` maps feature names of :mod:`farm_core.datasets.schema` to arrays with a leading observation
    axis ``(n_obs_steps, ...)``, oldest first: images ``(To, 96, 96, 3)`` uint8 RGB, ``observation.state``
    ``(To, D)`` float32, raw (the policy normalises). The result is ``(n_actions, action_dim)`` in the
    variant's :data:`~farm_core.datasets.schema.ACTION_NAMES` order, raw units; row 0 is the action for the
    newest observation's step (diffusion_policy slices its prediction from ``To - 1`` the same way).
    """

    def predict_chunk(self, obs: dict[str, np.ndarray]) -> np.ndarray: ...


@dataclass(frozen=True, slots=True)
class DecodedAction:
    """One action in runner terms: ``T_policy_body`` 4x4 target pose in the policy frame; gripper part."""

    T_policy_body: FloatArray
    width_m: float | None
    force_n: float | None
    closed: float | None


@dataclass(frozen=True)
class ActionLayout:
    """The action vector of a variant: names in order (pose 3 + 6D rotation, then width/force or closed)."""

    variant: Variant
    names: tuple[str, ...]

    @classmethod
    def for_variant(cls, variant: str) -> ActionLayout:
        v = check_variant(variant)
        return cls(v, ACTION_NAMES[v])

    @property
    def dim(self) -> int:
        return len(self.names)

    @property
    def gripper_scheme(self) -> Scheme:
        """The gripper controller scheme the variant's actions need."""
        if "gripper_closed" in self.names:
            return "binary"
        if "force_z" in self.names:
            return "dual"
        return "width"

    def decode(self, action: npt.ArrayLike) -> DecodedAction:
        a = np.asarray(action, dtype=np.float64).reshape(-1)
        if a.shape[0] != self.dim:
            raise DataError(
                f"action has {a.shape[0]} components, the '{self.variant}' layout needs {self.dim} ({self.names})"
            )
        idx = {n: i for i, n in enumerate(self.names)}
        pose = np.array([a[idx[n]] for n in POSE_NAMES])
        return DecodedAction(
            T_policy_body=matrix_from_pose9(pose),
            width_m=float(a[idx["width"]]) if "width" in idx else None,
            force_n=float(a[idx["force_z"]]) if "force_z" in idx else None,
            closed=float(a[idx["gripper_closed"]]) if "gripper_closed" in idx else None,
        )


# -- force estimation ------------------------------------------------------------------------------------
@dataclass(frozen=True, slots=True)
class ForceEstimate:
    """Force estimate of one tactile frame: total normal force (N, FEATS sign) and the 3x24x32 grid."""

    t_ns: int
    normal_n: float
    grid_n: FloatArray | None = None


ForceEstimator = Callable[[TactileFrame], ForceEstimate]


def ground_truth_force(frame: TactileFrame) -> ForceEstimate:
    """Simulation only: the frame's ground-truth grid as the estimate (use a FEATS estimator on hardware)."""
    if frame.grid_gt_n is None:
        raise ConfigurationError(
            "tactile frame has no ground-truth force grid: use a FEATS estimator (farm_core.force) for real sensors"
        )
    grid = np.asarray(frame.grid_gt_n, dtype=np.float64)
    return ForceEstimate(frame.t_ns, float(grid[2].sum()), grid)


# -- observations ------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class RigSnapshot:
    """The newest samples at a policy tick; ``T_policy_body`` is the end-effector pose in the policy frame."""

    t_ns: int
    T_policy_body: FloatArray
    camera: CameraFrame | None = None
    tactile: TactileFrame | None = None
    force: ForceEstimate | None = None
    gripper: GripperState | None = None
    arm: ArmState | None = None


class ObservationBuilder(Protocol):
    """Turns a snapshot into one observation step: feature name -> array (no observation axis)."""

    def __call__(self, snapshot: RigSnapshot) -> dict[str, np.ndarray]: ...


def resize_rgb(image: npt.NDArray[np.uint8], size: int = IMAGE_SIZE) -> npt.NDArray[np.uint8]:
    """HxWx3 uint8 RGB -> size x size x 3 (area interpolation)."""
    return np.asarray(cv2.resize(image, (size, size), interpolation=cv2.INTER_AREA), dtype=np.uint8)


@dataclass
class VariantObservationBuilder:
    """Builds the features a variant's policy sees from a snapshot.

    ``force_image_fn`` maps a 3x24x32 force grid to the 96x96x3 uint8 force image (needed by ``farm``;
    it must be the dataset builder's function so training and deployment agree).
    ``closed_width_m``: the vision-only binary state is 1 when the grip width is below it.
    Missing devices give zero images; a missing force estimate gives 0 N.
    """

    variant: Variant
    force_image_fn: Callable[[FloatArray], npt.NDArray[np.uint8]] | None = None
    closed_width_m: float = 0.03

    def __post_init__(self) -> None:
        self.variant = check_variant(self.variant)
        if FORCE_IMAGE in IMAGE_FEATURES[self.variant] and self.force_image_fn is None:
            raise ConfigurationError(f"variant '{self.variant}' needs force_image_fn (the dataset's force image)")

    def __call__(self, snapshot: RigSnapshot) -> dict[str, np.ndarray]:
        out: dict[str, np.ndarray] = {}
        blank = np.zeros((IMAGE_SIZE, IMAGE_SIZE, 3), dtype=np.uint8)
        for name in IMAGE_FEATURES[self.variant]:
            if name == IMAGE:
                out[name] = resize_rgb(snapshot.camera.image) if snapshot.camera is not None else blank
            elif name == TACTILE_IMAGE:
                img = snapshot.tactile.image if snapshot.tactile is not None else None
                out[name] = resize_rgb(img) if img is not None else blank
            elif name == FORCE_IMAGE and self.force_image_fn is not None:
                grid = snapshot.force.grid_n if snapshot.force is not None else None
                out[name] = self.force_image_fn(grid if grid is not None else np.zeros((3, 24, 32)))
        force_n = snapshot.force.normal_n if snapshot.force is not None else 0.0
        width_m = snapshot.gripper.width_m if snapshot.gripper is not None else 0.0
        pose = pose9_from_matrix(snapshot.T_policy_body)
        values = {"force_z": force_n, "width": width_m, "gripper_closed": float(width_m < self.closed_width_m)}
        values.update({n: float(pose[i]) for i, n in enumerate(POSE_NAMES)})
        out[STATE] = np.array([values[n] for n in STATE_NAMES[self.variant]], dtype=np.float32)
        return out


# -- the action schedule ---------------------------------------------------------------------------------
@dataclass
class LoadReport:
    kept: int
    dropped: int


@dataclass(frozen=True, slots=True)
class ScheduledAction:
    """An action with its time, its row in its chunk and the chunk's number (0, 1, ...)."""

    t_ns: int
    index: int
    chunk_id: int
    action: np.ndarray


class ActionSchedule:
    """Timestamped actions of the current chunk; thread-safe.

    Slot of an action at time ``t``: ``[t - dt/2, t + dt/2)``.
    """

    def __init__(self, dt_s: float) -> None:
        if dt_s <= 0:
            raise ConfigurationError("action dt must be > 0")
        self.dt_ns = s_to_ns(dt_s)
        self._lock = threading.Lock()
        self._queue: deque[ScheduledAction] = deque()
        self.dropped_on_load = 0
        self.dropped_on_tick = 0
        self.chunks = 0

    def load(
        self, t_obs_ns: int, chunk: np.ndarray, now_ns: int, n_steps: int, offset_steps: int = 0, latency_ns: int = 0
    ) -> LoadReport:
        """Replace the schedule with the first ``n_steps`` actions of ``chunk``; drop those already due.

        Action ``k`` gets time ``t_obs_ns + (k + offset_steps) * dt``; actions with a time before
        ``now_ns + latency_ns`` are dropped.
        """
        rows = np.asarray(chunk)[:n_steps]
        horizon = now_ns + latency_ns
        with self._lock:
            cid = self.chunks
            items = [
                ScheduledAction(t_obs_ns + (k + offset_steps) * self.dt_ns, k, cid, rows[k])
                for k in range(rows.shape[0])
            ]
            self._queue = deque(a for a in items if a.t_ns >= horizon)
            dropped = len(items) - len(self._queue)
            self.dropped_on_load += dropped
            self.chunks += 1
            return LoadReport(len(self._queue), dropped)

    def pop_due(self, now_ns: int) -> ScheduledAction | None:
        """The action whose slot contains ``now_ns`` (removed), after dropping those whose slot passed."""
        half = self.dt_ns // 2
        with self._lock:
            while self._queue and self._queue[0].t_ns + half <= now_ns:
                self._queue.popleft()
                self.dropped_on_tick += 1
            if self._queue and self._queue[0].t_ns - half <= now_ns:
                return self._queue.popleft()
            return None

    def remaining(self) -> int:
        with self._lock:
            return len(self._queue)

    def last_time_ns(self) -> int | None:
        """Time of the last scheduled action, None when empty."""
        with self._lock:
            return self._queue[-1].t_ns if self._queue else None

    @property
    def dropped(self) -> int:
        return self.dropped_on_load + self.dropped_on_tick


# -- configuration and results -----------------------------------------------------------------------------
def _pose_or_identity(T: tuple[tuple[float, ...], ...] | None) -> FloatArray:
    if T is None:
        return np.eye(4)
    m = np.asarray(T, dtype=np.float64)
    if m.shape != (4, 4):
        raise ConfigurationError(f"RunnerConfig pose must be 4x4, got shape {m.shape}")
    return m


@dataclass(frozen=True)
class RunnerConfig:
    """Runner timing and frames.

    ``action_dt_s``: time between consecutive actions of a chunk (default ``1 / policy_rate_hz``); it must
    be the training dataset's step (tactile period x ``SyncConfig.subsample``). Actions run at their own
    times, so a tick rate other than ``1 / action_dt_s`` drops or holds actions, never stretches the plan.
    ``n_action_steps``: execution horizon, actions used from each chunk (16).
    ``prefetch_margin_steps``: inference of the next chunk starts when the scheduled actions cover less
    than the expected inference time plus this many steps.
    ``action_latency_s``: actions due before ``arrival + action_latency_s`` are dropped on arrival.
    ``simulated_inference_latency_s``: stepped mode only; a chunk becomes available this long after its
    observation (None: the measured inference time).
    ``T_base_policy``: pose of the policy (dataset) frame in the robot base; ``T_body_ee``: end effector in
    the gripper body frame the policy predicts (both identity when None).
    ``max_duration_s``: the rollout ends after this much rig time.
    ``warm_start``: real-time mode: infer the first chunk before the rollout clock starts (its actions
    are still dropped if stale), so the first ticks do not wait for it.
    ``inference_nice``: real-time mode, Linux: the inference thread's nice increment, so that its CPU work
    (and the torch threads it starts) yields to the control threads (0: unchanged).
    """

    policy_rate_hz: float = 7.0
    action_dt_s: float | None = None
    n_action_steps: int = 16
    first_action_offset_steps: int = 0
    n_obs_steps: int = 2
    prefetch_margin_steps: int = 1
    action_latency_s: float = 0.0
    simulated_inference_latency_s: float | None = 0.0
    tactile_timeout_s: float = 0.5
    max_duration_s: float = 60.0
    warm_start: bool = True
    inference_nice: int = 10
    T_base_policy: tuple[tuple[float, ...], ...] | None = None
    T_body_ee: tuple[tuple[float, ...], ...] | None = None

    def __post_init__(self) -> None:
        if self.policy_rate_hz <= 0 or (self.action_dt_s is not None and self.action_dt_s <= 0):
            raise ConfigurationError("RunnerConfig: policy_rate_hz and action_dt_s must be > 0")
        if self.n_action_steps < 1 or self.n_obs_steps < 1:
            raise ConfigurationError("RunnerConfig: n_action_steps and n_obs_steps must be >= 1")
        _pose_or_identity(self.T_base_policy)
        _pose_or_identity(self.T_body_ee)

    @property
    def dt_s(self) -> float:
        return self.action_dt_s if self.action_dt_s is not None else 1.0 / self.policy_rate_hz


@dataclass
class RunResult:
    """Outcome and timing statistics of one runner session.

    ``reason``: ``"duration"``, ``"done"`` (the done callback said so), ``"stopped"``, ``"safety"`` or
    ``"error"``; ``error`` the message in the last two cases. ``ticks_waiting_on_inference``: policy
    ticks after the first chunk at which no action was scheduled because the next chunk had not arrived
    (the tick itself never blocks). ``control_periods_s``/``policy_periods_s``: measured intervals between
    consecutive gripper steps / policy ticks (rig clock); ``executed``: (chunk number, row in the chunk,
    lateness s = tick time - action time) of every executed action; ``control_latency_s``: tactile frame time to
    controller step. ``force_trace``: (t_s since start, filtered normal force N).
    """

    reason: str = "duration"
    error: str | None = None
    duration_s: float = 0.0
    policy_ticks: int = 0
    actions_executed: int = 0
    actions_dropped: int = 0
    ticks_without_action: int = 0
    ticks_waiting_on_inference: int = 0
    chunks: int = 0
    control_steps: int = 0
    safety_clamps: int = 0
    inference_latency_s: list[float] = field(default_factory=list)
    control_periods_s: list[float] = field(default_factory=list)
    control_latency_s: list[float] = field(default_factory=list)
    policy_periods_s: list[float] = field(default_factory=list)
    force_trace: list[tuple[float, float]] = field(default_factory=list)
    executed: list[tuple[int, int, float]] = field(default_factory=list)


DoneFn = Callable[[RigSnapshot], bool]


class PolicyRunner:
    """Executes a :class:`ChunkPolicy` on a rig with an arm, a gripper and a tactile sensor."""

    def __init__(
        self,
        rig: Rig,
        policy: ChunkPolicy,
        layout: ActionLayout,
        observe: ObservationBuilder,
        force_estimator: ForceEstimator = ground_truth_force,
        controller: DualModeController | None = None,
        config: RunnerConfig | None = None,
        safety: SafetyLimits | None = None,
        done: DoneFn | None = None,
    ) -> None:
        if rig.arm is None or rig.gripper is None or rig.tactile is None:
            raise ConfigurationError(f"rig '{rig.name}' needs an arm, a gripper and a tactile sensor to run a policy")
        self.rig = rig
        self.arm = rig.arm
        self.gripper = rig.gripper
        self.tactile = rig.tactile
        self.clock = rig.clock
        self.policy = policy
        self.layout = layout
        self.observe = observe
        self.force_estimator = force_estimator
        self.config = config or RunnerConfig()
        self.controller = controller or DualModeController(self.gripper, scheme=layout.gripper_scheme)
        self.safety = safety or SafetyLimits()
        self.done = done
        self.T_base_policy = _pose_or_identity(self.config.T_base_policy)
        self.T_body_ee = _pose_or_identity(self.config.T_body_ee)
        self.schedule = ActionSchedule(self.config.dt_s)
        self._history: deque[tuple[int, dict[str, np.ndarray]]] = deque(maxlen=self.config.n_obs_steps)
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._latest_force: ForceEstimate | None = None
        self._last_target: FloatArray | None = None
        self._in_flight = False
        self._latency_est_s = 0.0
        self._result = RunResult()
        self._t0_ns = 0
        self._last_control_ns: int | None = None
        self._last_tick_ns: int | None = None

    # -- shared pieces --------------------------------------------------------------------------------
    def stop(self) -> None:
        """Ask a running session to end after the current tick."""
        self._stop.set()

    @property
    def result(self) -> RunResult:
        """The statistics so far (complete once a run method returned)."""
        return self._result

    def snapshot(self) -> RigSnapshot:
        """The newest samples of every device, with the arm pose in the policy frame."""
        arm_state = self.arm.read_latest(1e9) if self.arm.sample_count else None
        T_base_ee = arm_state.T_base_ee if arm_state is not None else self.arm.current_pose()
        T_policy_body = np.linalg.inv(self.T_base_policy) @ T_base_ee @ np.linalg.inv(self.T_body_ee)
        cam = self.rig.camera
        return RigSnapshot(
            t_ns=self.clock.now_ns(),
            T_policy_body=T_policy_body,
            camera=cam.read_latest(1e9) if cam is not None and cam.sample_count else None,
            tactile=self.tactile.read_latest(1e9) if self.tactile.sample_count else None,
            force=self._latest_force,
            gripper=self.gripper.read_latest(1e9) if self.gripper.sample_count else None,
            arm=arm_state,
        )

    def observation(self) -> tuple[int, dict[str, np.ndarray]]:
        """The stacked history ``(n_obs_steps, ...)`` per feature (oldest first, the first step repeated
        while the history is short) and the newest step's time."""
        with self._lock:
            hist = list(self._history)
        if not hist:
            raise DataError("no observation captured yet: the runner must tick before inferring")
        while len(hist) < self.config.n_obs_steps:
            hist.insert(0, hist[0])
        obs = {k: np.stack([h[1][k] for h in hist]) for k in hist[-1][1]}
        return hist[-1][0], obs

    def _check_arm(self) -> ArmState | None:
        """Raise SafetyError if the arm is in error or its external wrench exceeds the limits."""
        self.safety.check_arm_error(self.arm.error)
        if not self.arm.sample_count:
            return None
        state = self.arm.read_latest(1e9)
        self.safety.check_wrench(state.wrench_ee)
        return state

    def _control_step(self, frame: TactileFrame) -> None:
        """One gripper step on a tactile frame; the wrench limit is checked here too (the fastest loop)."""
        now = self.clock.now_ns()
        self._check_arm()
        est = self.force_estimator(frame)
        self._latest_force = est
        dt = None
        if self._last_control_ns is not None:
            dt_ns = now - self._last_control_ns
            dt = dt_ns / NS_PER_S if dt_ns > 0 else None
        status = self.controller.step(est.normal_n, dt_s=dt, t_ns=frame.t_ns)
        r = self._result
        r.control_steps += 1
        r.force_trace.append(((frame.t_ns - self._t0_ns) / NS_PER_S, status.force_filtered_n))
        r.control_latency_s.append((now - frame.t_ns) / NS_PER_S)
        if self._last_control_ns is not None:
            r.control_periods_s.append((now - self._last_control_ns) / NS_PER_S)
        self._last_control_ns = now

    def _apply(self, action: np.ndarray, dt_s: float) -> None:
        a = self.layout.decode(action)
        T_target = self.T_base_policy @ a.T_policy_body @ self.T_body_ee
        prev = self._last_target if self._last_target is not None else self.arm.current_pose()
        T_safe, _ = self.safety.clamp_target(T_target, prev, dt_s)
        self.arm.send_target(T_safe)
        self._last_target = T_safe
        if a.closed is not None:
            self.controller.set_binary_target(a.closed)
        elif a.width_m is not None:
            self.controller.set_target(a.width_m, a.force_n)

    def _policy_tick(self, now_ns: int, before_act: Callable[[int], None] | None = None) -> bool:
        """One policy tick; returns True when the done callback says the task is over.

        ``before_act(now_ns)`` runs after the observation step was captured and before the due action is
        taken (stepped mode loads a zero-latency chunk there, so its first action is not already stale).
        """
        r = self._result
        snap = self._capture()
        if self._last_tick_ns is not None:
            r.policy_periods_s.append((now_ns - self._last_tick_ns) / NS_PER_S)
        self._last_tick_ns = now_ns
        r.policy_ticks += 1
        if before_act is not None:
            before_act(now_ns)
        due = self.schedule.pop_due(now_ns)
        if due is None:
            r.ticks_without_action += 1
            if r.chunks > 0 and self.schedule.remaining() == 0:
                r.ticks_waiting_on_inference += 1
        else:
            period_s = 1.0 / self.config.policy_rate_hz
            self._apply(due.action, period_s)
            r.actions_executed += 1
            r.executed.append((due.chunk_id, due.index, (now_ns - due.t_ns) / NS_PER_S))
        return bool(self.done is not None and self.done(snap))

    def _capture(self) -> RigSnapshot:
        """Safety check, snapshot, and one observation step appended to the history."""
        self._check_arm()
        snap = self.snapshot()
        step = self.observe(snap)
        with self._lock:
            self._history.append((snap.t_ns, step))
        return snap

    def _needs_inference(self, now_ns: int) -> bool:
        if self._in_flight:
            return False
        last = self.schedule.last_time_ns()
        if last is None:
            return True
        lead_s = self._latency_est_s + self.config.prefetch_margin_steps * self.config.dt_s
        return (last - now_ns) / NS_PER_S <= lead_s

    def _infer(self) -> tuple[int, np.ndarray, float]:
        t_obs, obs = self.observation()
        t0 = time.perf_counter()
        chunk = np.asarray(self.policy.predict_chunk(obs))
        latency = time.perf_counter() - t0
        if chunk.ndim != 2 or chunk.shape[1] != self.layout.dim:
            raise DataError(
                f"policy returned a chunk of shape {chunk.shape}; expected (n_actions, {self.layout.dim}) "
                f"for the '{self.layout.variant}' action layout"
            )
        # the lead is sized for the slowest recent inference
        self._latency_est_s = max(latency, 0.8 * self._latency_est_s)
        self._result.inference_latency_s.append(latency)
        return t_obs, chunk, latency

    def _load(self, t_obs: int, chunk: np.ndarray) -> None:
        c = self.config
        self.schedule.load(
            t_obs,
            chunk,
            self.clock.now_ns(),
            c.n_action_steps,
            c.first_action_offset_steps,
            s_to_ns(c.action_latency_s),
        )
        self._result.chunks = self.schedule.chunks

    def _begin(self) -> None:
        self._stop.clear()
        self._result = RunResult()
        self._history.clear()
        self._t0_ns = self.clock.now_ns()
        self._last_control_ns = None
        self._last_tick_ns = None
        self._last_target = None
        self._in_flight = False
        self.schedule = ActionSchedule(self.config.dt_s)
        self.controller.reset()
        self.safety.clamps = 0

    def _finish(self, reason: str, error: str | None = None) -> RunResult:
        r = self._result
        if r.reason not in ("safety", "error"):
            r.reason, r.error = reason, error
        r.duration_s = (self.clock.now_ns() - self._t0_ns) / NS_PER_S
        r.actions_dropped = self.schedule.dropped
        r.chunks = self.schedule.chunks
        r.safety_clamps = self.safety.clamps
        try:
            self.arm.stop()
        except FarmError as err:
            log.warning("arm stop after the rollout failed: %s", err)
        return r

    def _fail(self, err: BaseException) -> None:
        r = self._result
        if r.reason in ("safety", "error"):
            return
        r.reason = "safety" if isinstance(err, SafetyError) else "error"
        r.error = str(err)
        self._stop.set()

    # -- stepped mode ----------------------------------------------------------------------------------
    def run_stepped(self, advance: Callable[[float], None], duration_s: float | None = None) -> RunResult:
        """Run in simulation time: ``advance(dt_s)`` must move the simulation (and the rig clock) on by
        ``dt_s``. The loop advances one tactile period at a time; inference runs synchronously and its
        chunk is released ``simulated_inference_latency_s`` of simulation time after its observation."""
        c = self.config
        limit_s = c.max_duration_s if duration_s is None else duration_s
        frame_dt = 1.0 / self.tactile.rate_hz
        period_ns = s_to_ns(1.0 / c.policy_rate_hz)
        self._begin()
        next_tick = self.clock.now_ns()
        pending: list[tuple[int, int, np.ndarray]] = []  # (release time, t_obs, chunk)
        last_seq = -1

        def release(now_ns: int) -> None:
            while pending and now_ns >= pending[0][0]:
                _, t_obs, chunk = pending.pop(0)
                self._load(t_obs, chunk)
                self._in_flight = False
            if self._needs_inference(now_ns):
                t_obs, chunk, latency = self._infer()
                lat = latency if c.simulated_inference_latency_s is None else c.simulated_inference_latency_s
                self._latency_est_s = lat
                self._in_flight = True
                if t_obs + s_to_ns(lat) <= now_ns:
                    self._load(t_obs, chunk)
                    self._in_flight = False
                else:
                    pending.append((t_obs + s_to_ns(lat), t_obs, chunk))

        reason = "duration"
        try:
            while not self._stop.is_set():
                now = self.clock.now_ns()
                if (now - self._t0_ns) / NS_PER_S >= limit_s:
                    break
                if now >= next_tick:
                    if self._policy_tick(now, release):
                        reason = "done"
                        break
                    next_tick += period_ns
                elif pending and now >= pending[0][0]:
                    release(now)
                advance(frame_dt)
                if self.tactile.sample_count:
                    frame = self.tactile.read_latest(1e9)
                    if frame.seq != last_seq:
                        last_seq = frame.seq
                        self._control_step(frame)
        except (FarmError, ValueError) as err:
            self._fail(err)
        if self._stop.is_set() and self._result.reason not in ("safety", "error"):
            reason = "stopped"
        return self._finish(reason)

    # -- real-time mode --------------------------------------------------------------------------------
    def run_realtime(self, duration_s: float | None = None) -> RunResult:
        """Run on the host clock: the gripper loop (one step per tactile frame) and the inference worker
        on their own threads, the policy ticks on this thread at fixed deadlines."""
        c = self.config
        limit_s = c.max_duration_s if duration_s is None else duration_s
        self._begin()
        trigger = threading.Event()
        gripper_thread = threading.Thread(target=self._gripper_loop, name="gripper-loop", daemon=True)
        infer_thread = threading.Thread(target=self._infer_loop, args=(trigger,), name="inference", daemon=True)
        gripper_thread.start()
        infer_thread.start()
        period_ns = s_to_ns(1.0 / c.policy_rate_hz)
        k = 0
        reason = "duration"
        try:
            if c.warm_start:
                # as diffusion_policy's real-robot eval: the clock starts once the first chunk exists
                self._capture()
                t_obs, chunk, _ = self._infer()
                self._load(t_obs, chunk)
                self._t0_ns = self.clock.now_ns()
            start_wall = time.monotonic_ns()
            while not self._stop.is_set():
                deadline = start_wall + k * period_ns
                wait = (deadline - time.monotonic_ns()) / NS_PER_S
                if wait > 0 and self._stop.wait(wait):
                    break
                if (time.monotonic_ns() - start_wall) / NS_PER_S >= limit_s:
                    break
                now = self.clock.now_ns()
                if self._policy_tick(now):
                    reason = "done"
                    break
                if self._needs_inference(now):
                    self._in_flight = True
                    trigger.set()
                k += 1
                # skip deadlines that have already passed instead of bunching ticks
                while start_wall + k * period_ns < time.monotonic_ns() - period_ns:
                    k += 1
        except (FarmError, ValueError) as err:
            self._fail(err)
        stopped_by_user = self._stop.is_set() and self._result.reason not in ("safety", "error")
        control_s = (self.clock.now_ns() - self._t0_ns) / NS_PER_S
        self._stop.set()
        trigger.set()
        gripper_thread.join(timeout=2.0)
        infer_thread.join(timeout=30.0)
        if stopped_by_user and reason == "duration":
            reason = "stopped"
        result = self._finish(reason)
        result.duration_s = control_s  # not the wait for an inference still in flight
        return result

    def _gripper_loop(self) -> None:
        timeout = self.config.tactile_timeout_s
        try:
            while not self._stop.is_set():
                try:
                    frame = self.tactile.read(timeout_s=timeout)
                except DeviceError:
                    if self._stop.is_set():
                        return
                    raise
                self._control_step(frame)
        except (FarmError, ValueError) as err:
            self._fail(err)

    def _infer_loop(self, trigger: threading.Event) -> None:
        if self.config.inference_nice and hasattr(os, "setpriority"):
            try:  # per-thread on Linux: this thread (and threads it creates) yields to the control loop
                os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), self.config.inference_nice)
            except OSError as err:
                log.debug("could not lower the inference thread's priority: %s", err)
        try:
            while not self._stop.is_set():
                if not trigger.wait(timeout=0.1):
                    continue
                trigger.clear()
                if self._stop.is_set():
                    return
                t_obs, chunk, _ = self._infer()
                self._load(t_obs, chunk)
                self._in_flight = False
        except (FarmError, ValueError) as err:
            self._fail(err)
        except Exception as err:  # a policy bug must end the rollout, not hang it
            log.exception("policy inference failed")
            self._fail(err)


def percentile_ms(values_s: list[float], q: float) -> float:
    """The q-th percentile of durations given in seconds, in milliseconds (nan when empty)."""
    if not values_s:
        return math.nan
    return float(np.percentile(np.asarray(values_s) * 1e3, q))
