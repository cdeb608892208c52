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

The pieces: the policy contract and the action layout (:mod:`farm_core.control.actions`), what the runner
observes (:mod:`farm_core.control.observation`), the action schedule (:mod:`farm_core.control.schedule`),
the configuration and the result of a session (:mod:`farm_core.control.runner_config`).
"""

from __future__ import annotations

import logging
import os
import threading
import time
from collections import deque
from collections.abc import Callable

import numpy as np

from farm_core.clock import NS_PER_S, s_to_ns
from farm_core.control.actions import ActionLayout, ChunkPolicy
from farm_core.control.dual_mode import DualModeController
from farm_core.control.observation import (
    ForceEstimate,
    ForceEstimateFn,
    ObservationBuilder,
    RigSnapshot,
    ground_truth_force,
)
from farm_core.control.runner_config import FloatArray, RunnerConfig, RunResult, pose_or_identity
from farm_core.control.safety import SafetyLimits
from farm_core.control.schedule import ActionSchedule
from farm_core.devices.samples import ArmState, TactileFrame
from farm_core.errors import ConfigurationError, DataError, DeviceError, FarmError, SafetyError
from farm_core.rig.rig import Rig

log = logging.getLogger(__name__)


DoneFn = Callable[[RigSnapshot], bool]


class PolicyRunner:
    """Executes a :class:`ChunkPolicy` on a rig with an arm, a gripper and a tactile sensor."""

    def __init__(
        self,
        rig: Rig,
        policy: ChunkPolicy,
        layout: ActionLayout,
        observe: ObservationBuilder,
        force_estimator: ForceEstimateFn = ground_truth_force,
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
        self.T_base_policy = pose_or_identity(self.config.T_base_policy)
        self.T_body_ee = pose_or_identity(self.config.T_body_ee)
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
