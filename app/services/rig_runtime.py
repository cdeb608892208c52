"""The lab runtime: the one owner of the rig inside the server process.

Web handlers ask it to do things; it accepts one command at a time (a second concurrent or conflicting
command raises :class:`ConflictError`, answered 409), and only its own threads (the recorder, the
operator/policy thread) command hardware. The emergency stop is always accepted: it never waits for the
command lock, disables the gripper torque and stops the arm directly from the caller's thread, then tells
the running activity to end.

States: ``unavailable`` (rig not connected), ``idle``, ``recording``, ``rollout``, ``estopped``.

Live views attach with :meth:`RigRuntime.subscribe`: every state change, episode and rollout event is
published to the subscribers as a :class:`RuntimeEvent`, and :attr:`RigRuntime.rig` gives direct read
access to the devices' latest samples.
"""

from __future__ import annotations

import contextlib
import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from enum import StrEnum
from typing import Any

from app.services.activities import (
    EpisodeFiles,
    RecorderSession,
    RecordingRequest,
    RolloutNotStartedError,
    RolloutRequest,
    RolloutResult,
    StopSignal,
)
from app.services.default_adapters import RuntimeAdapters
from app.services.errors import ConflictError, UnavailableError
from farm_core.devices.faults import device_fault
from farm_core.errors import FarmError
from farm_core.rig import Rig

log = logging.getLogger(__name__)


class RuntimeState(StrEnum):
    unavailable = "unavailable"
    idle = "idle"
    recording = "recording"
    rollout = "rollout"
    estopped = "estopped"


@dataclass(frozen=True)
class RuntimeEvent:
    """Published to subscribers: ``kind`` (state, episode, rollout, estop, operator) and its data."""

    kind: str
    data: dict[str, Any]
    t_ns: int = field(default_factory=time.monotonic_ns)


@dataclass
class EpisodeEnd:
    """How a recording ended: ``status`` saved | discarded | incomplete, and its files."""

    episode_id: int
    status: str
    files: EpisodeFiles


@dataclass(frozen=True)
class RuntimeSnapshot:
    """A consistent view of the runtime for the status endpoint."""

    state: RuntimeState
    rig_name: str | None
    kind: str | None
    is_sim: bool
    message: str | None
    devices: dict[str, dict[str, Any]]
    episode_id: int | None
    run_id: int | None
    operator_running: bool
    operator_result: dict[str, Any] | None
    estop_at_ns: int | None
    rollout_index: int | None
    live_stats: dict[str, Any]


def _safety_call(what: str, fn: Callable[[], None]) -> None:
    """One e-stop device call; a failure is logged, never raised (the other call must still run)."""
    try:
        fn()
    except Exception:
        log.exception("e-stop: %s failed", what)


EpisodeCallback = Callable[[EpisodeEnd], None]
RolloutCallback = Callable[[RolloutResult], None]
RunFinishedCallback = Callable[[int, str, str | None], None]  # run_id, status, error


@dataclass
class _Recording:
    request: RecordingRequest
    session: RecorderSession
    on_end: EpisodeCallback
    stop: StopSignal
    operator_thread: threading.Thread | None = None
    operator_result: dict[str, Any] | None = None
    ended: bool = False


@dataclass
class _Rollouts:
    request: RolloutRequest
    stop: StopSignal
    thread: threading.Thread | None = None
    index: int | None = None


class RigRuntime:
    """Owns the rig; see the module docstring for the rules."""

    def __init__(self, rig_factory: Callable[[], Rig], adapters: RuntimeAdapters | None = None) -> None:
        self._rig_factory = rig_factory
        self.adapters = adapters or RuntimeAdapters()
        self.rig: Rig | None = None
        self._state = RuntimeState.unavailable
        self._message: str | None = "not started"
        self._state_lock = threading.RLock()  # short critical sections only
        self._command_lock = threading.Lock()  # one command at a time
        self._recording: _Recording | None = None
        self._rollouts: _Rollouts | None = None
        self._estop_at_ns: int | None = None
        self._listeners: list[Callable[[RuntimeEvent], None]] = []
        self._safety_threads: list[threading.Thread] = []
        #: how long an e-stop waits for the device calls before it answers (they go on afterwards): long
        #: enough for a gripper's torque-off write and an arm's stop, far below the API's one-second bound
        self.estop_wait_s = 0.25
        #: the same for a rig with its own non-blocking emergency stop (``rig.estop``), which has run first
        self.estop_wait_stopped_s = 0.030

    # -- lifecycle ---------------------------------------------------------------------------------
    def start(self) -> None:
        """Build and connect the rig; on failure stay ``unavailable`` with the error as the message."""
        with self._command():
            self._connect_rig()

    def _connect_rig(self) -> None:
        try:
            rig = self._rig_factory()
            rig.connect()
        except (FarmError, OSError, ImportError) as err:
            log.warning("rig not available: %s", err)
            self._set_state(RuntimeState.unavailable, f"rig not available: {err}")
            return
        self.rig = rig
        self._set_state(RuntimeState.idle, None)

    def close(self) -> None:
        """End any activity (a recording is kept as incomplete) and disconnect the rig."""
        self.estop("server shutting down", publish_state=False)
        self._join_activity(timeout_s=10.0)
        rig, self.rig = self.rig, None
        if rig is not None:
            with contextlib.suppress(Exception):
                rig.disconnect()
        self._set_state(RuntimeState.unavailable, "stopped")

    # -- subscribers (live view hook) ------------------------------------------------------------------
    def subscribe(self, listener: Callable[[RuntimeEvent], None]) -> Callable[[], None]:
        """Call ``listener`` (from runtime threads; keep it quick) on every event; returns an unsubscribe."""
        with self._state_lock:
            self._listeners.append(listener)

        def unsubscribe() -> None:
            with self._state_lock, contextlib.suppress(ValueError):
                self._listeners.remove(listener)

        return unsubscribe

    def _emit(self, kind: str, **data: Any) -> None:
        with self._state_lock:
            listeners = list(self._listeners)
        event = RuntimeEvent(kind, data)
        for listener in listeners:
            try:
                listener(event)
            except Exception:
                log.exception("runtime listener failed on %s", kind)

    # -- state ---------------------------------------------------------------------------------------
    @property
    def state(self) -> RuntimeState:
        return self._state

    def _set_state(self, state: RuntimeState, message: str | None, publish: bool = True) -> None:
        with self._state_lock:
            changed = state != self._state or message != self._message
            self._state = state
            self._message = message
        if changed and publish:
            self._emit("state", state=str(state), message=message)

    @contextlib.contextmanager
    def _command(self) -> Any:
        if not self._command_lock.acquire(blocking=False):
            raise ConflictError("the rig is busy with another command; retry when it has finished")
        try:
            yield
        finally:
            self._command_lock.release()

    def _require(self, *states: RuntimeState) -> Rig:
        if self._state not in states:
            if self._state == RuntimeState.estopped:
                raise ConflictError("the emergency stop is active: check the rig, then POST /api/v1/rig/reset")
            if self._state == RuntimeState.unavailable:
                raise UnavailableError(f"the rig is not available ({self._message}); fix it and reset")
            want = " or ".join(str(s) for s in states)
            raise ConflictError(f"the rig is {self._state}, this command needs it {want}")
        assert self.rig is not None
        return self.rig

    def require_idle(self) -> None:
        """Raise the 409/503 error a command needing the idle rig would raise now (nothing else happens)."""
        self._require(RuntimeState.idle)

    def snapshot(self) -> RuntimeSnapshot:
        """Current state, devices and activity (never blocks on a running command)."""
        rig = self.rig
        devices: dict[str, dict[str, Any]] = {}
        if rig is not None:
            for kind, dev in rig.devices().items():
                devices[kind] = {
                    "name": dev.name,
                    "connected": dev.connected,
                    "samples": dev.sample_count,
                    "error": device_fault(dev),
                }
        with self._state_lock:
            rec, ro = self._recording, self._rollouts
            live: dict[str, Any] = {}
            if rec is not None and not rec.ended:
                with contextlib.suppress(Exception):
                    live = dict(rec.session.live_stats())
            return RuntimeSnapshot(
                state=self._state,
                rig_name=rig.name if rig is not None else None,
                kind=("sim" if rig.is_sim else "hardware") if rig is not None else None,
                is_sim=bool(rig.is_sim) if rig is not None else False,
                message=self._message,
                devices=devices,
                episode_id=rec.request.episode_id if rec is not None and not rec.ended else None,
                run_id=ro.request.run_id if ro is not None else None,
                operator_running=bool(rec and rec.operator_thread and rec.operator_thread.is_alive()),
                operator_result=rec.operator_result if rec is not None else None,
                estop_at_ns=self._estop_at_ns,
                rollout_index=ro.index if ro is not None else None,
                live_stats=live,
            )

    # -- emergency stop ----------------------------------------------------------------------------------
    def estop(self, reason: str = "emergency stop", publish_state: bool = True) -> float:
        """Stop everything now; always accepted. Returns the seconds it took to make the rig safe."""
        t0 = time.perf_counter()
        with self._state_lock:
            prev = self._state
            rec, ro = self._recording, self._rollouts
            if prev != RuntimeState.unavailable:
                self._state = RuntimeState.estopped
                self._message = reason
            self._estop_at_ns = time.monotonic_ns()
        for sig in (rec.stop if rec else None, ro.stop if ro else None):
            if sig is not None:
                sig.emergency_at_ns = time.monotonic_ns()
                sig.set()  # first, so that no control tick in flight sends the stopped arm a new target
        self._make_safe()
        # activities in worlds of their own (expert episodes, simulated rollouts) make those safe too
        for sig in (rec.stop if rec else None, ro.stop if ro else None):
            if sig is not None:
                sig.emergency()
        took_s = time.perf_counter() - t0
        if prev != RuntimeState.unavailable and publish_state:
            self._emit("estop", reason=reason, took_ms=took_s * 1e3, previous=str(prev))
            self._emit("state", state=str(RuntimeState.estopped), message=reason)
        if rec is not None:
            # close the episode off the caller's thread: the e-stop answer must not wait for file IO
            threading.Thread(target=self._end_recording, args=(rec, "incomplete"), daemon=True).start()
        return took_s

    def _make_safe(self) -> None:
        """Gripper torque off and arm stopped. The two device calls run on safety threads of their own, side by
        side (a driver may wait for a lock of its own, and the arm's stop waits until it rests); this waits
        for both up to :attr:`estop_wait_s`, so that the answer normally confirms a safe rig."""
        rig = self.rig
        if rig is None:
            return
        if rig.estop is not None:
            # a rig that can stop without waiting (the simulated one: for its physics step lock, held through
            # renders) does so first
            rig.estop.emergency_stop()
        calls: list[tuple[str, Callable[[], None]]] = []
        if rig.gripper is not None and rig.gripper.connected:
            gripper = rig.gripper
            calls.append(("gripper torque off", lambda: gripper.set_torque(False)))
        if rig.arm is not None and rig.arm.connected:
            calls.append(("arm stop", rig.arm.emergency_stop))
        threads = [
            threading.Thread(target=_safety_call, args=(what, fn), name=f"farm-estop-{i}", daemon=True)
            for i, (what, fn) in enumerate(calls)
        ]
        with self._state_lock:
            self._safety_threads.extend(threads)
        for th in threads:
            th.start()
        # a rig that stopped itself above is safe already: its device calls only repeat that
        wait_s = self.estop_wait_stopped_s if rig.estop is not None else self.estop_wait_s
        deadline = time.monotonic() + wait_s
        for th in threads:
            th.join(max(0.0, deadline - time.monotonic()))

    def _join_safety(self, timeout_s: float) -> None:
        with self._state_lock:
            threads, self._safety_threads = self._safety_threads, []
        for th in threads:
            th.join(timeout_s)

    def reset(self) -> None:
        """Leave the e-stop (re-enable the gripper, recover the arm) or retry connecting the rig."""
        with self._command():
            if self._state == RuntimeState.unavailable:
                self._connect_rig()
                if self._state == RuntimeState.unavailable:
                    raise UnavailableError(self._message or "the rig is not available")
                return
            if self._state != RuntimeState.estopped:
                raise ConflictError(f"reset is for the e-stopped or unavailable rig; the rig is {self._state}")
            self._join_activity(timeout_s=10.0)
            self._join_safety(timeout_s=10.0)  # the e-stop's device calls must not undo the reset
            rig = self.rig
            assert rig is not None
            if rig.arm is not None and rig.arm.connected and rig.arm.error is not None:
                rig.arm.recover()
            if rig.gripper is not None and rig.gripper.connected:
                rig.gripper.set_torque(True)
            self._estop_at_ns = None
            self._set_state(RuntimeState.idle, None)

    def _join_activity(self, timeout_s: float) -> None:
        deadline = time.monotonic() + timeout_s
        with self._state_lock:
            rec, ro = self._recording, self._rollouts
        for th in (rec.operator_thread if rec else None, ro.thread if ro else None):
            if th is not None and th is not threading.current_thread():
                th.join(max(0.0, deadline - time.monotonic()))
        while time.monotonic() < deadline:
            with self._state_lock:
                if self._recording is None:
                    return
            time.sleep(0.01)

    # -- recording -------------------------------------------------------------------------------------
    def start_recording(self, request: RecordingRequest, on_end: EpisodeCallback) -> None:
        """Start recording an episode; ``on_end`` is called exactly once when it ends (by any path)."""
        with self._command():
            rig = self._require(RuntimeState.idle)
            stop = StopSignal()
            session = self.adapters.recorder(rig, request, stop)
            rec = _Recording(request=request, session=session, on_end=on_end, stop=stop)
            with self._state_lock:
                if self._state != RuntimeState.idle:  # e-stopped while the recorder started
                    estopped = True
                else:
                    estopped = False
                    self._recording = rec
                    self._state = RuntimeState.recording
                    self._message = f"recording episode {request.episode_id}"
            if estopped:
                self._end_recording(rec, "incomplete")
                raise ConflictError("the emergency stop was pressed while the recording started")
            self._emit("state", state=str(RuntimeState.recording), message=self._message)
            self._emit("episode", episode_id=request.episode_id, event="started")
            if request.operator == "expert":
                th = threading.Thread(target=self._run_operator, args=(rec,), name="farm-operator", daemon=True)
                rec.operator_thread = th
                th.start()

    def _run_operator(self, rec: _Recording) -> None:
        rig = self.rig
        assert rig is not None
        try:
            result = self.adapters.operator(rig, rec.request, rec.session, rec.stop)
        except Exception as err:
            log.exception("operator failed")
            result = {"error": str(err)}
        rec.operator_result = result
        self._emit("operator", episode_id=rec.request.episode_id, event="finished", result=result)

    def finish_recording(self, action: str) -> EpisodeEnd:
        """End the current recording: ``save`` (keep), ``discard`` (remove), ``stop`` (keep as incomplete)."""
        if action not in ("save", "discard", "stop"):
            raise ValueError(f"unknown recording action {action!r}")
        with self._command():
            self._require(RuntimeState.recording)
            with self._state_lock:
                rec = self._recording
            assert rec is not None
            rec.stop.set()
            if rec.operator_thread is not None:
                rec.operator_thread.join(timeout=10.0)
            status = {"save": "saved", "discard": "discarded", "stop": "incomplete"}[action]
            end = self._end_recording(rec, status)
            if end is None:
                raise ConflictError("the recording already ended (emergency stop)")
            return end

    def _end_recording(self, rec: _Recording, status: str) -> EpisodeEnd | None:
        with self._state_lock:
            if rec.ended:
                return None
            rec.ended = True
        rec.stop.set()
        th = rec.operator_thread
        if th is not None and th is not threading.current_thread():
            th.join(timeout=30.0)  # the operator must not step a world the recorder is closing
        try:
            if status == "saved":
                files = rec.session.save()
            elif status == "discarded":
                rec.session.discard()
                files = EpisodeFiles(path=None, stream_stats={}, duration_s=None)
            else:
                files = rec.session.stop()
        except Exception as err:
            log.exception("closing episode %s failed", rec.request.episode_id)
            files = EpisodeFiles(path=str(rec.request.episode_dir), stream_stats={"error": str(err)}, duration_s=None)
            status = "incomplete"
        end = EpisodeEnd(rec.request.episode_id, status, files)
        try:
            rec.on_end(end)
        except Exception:
            log.exception("episode end callback failed")
        with self._state_lock:
            if self._recording is rec:
                self._recording = None
            if self._state == RuntimeState.recording:
                self._state = RuntimeState.idle
                self._message = None
                back_to_idle = True
            else:
                back_to_idle = False
        self._emit("episode", episode_id=rec.request.episode_id, event=status)
        if back_to_idle:
            self._emit("state", state=str(RuntimeState.idle), message=None)
        return end

    # -- rollouts ---------------------------------------------------------------------------------------
    def start_rollouts(
        self, request: RolloutRequest, on_rollout: RolloutCallback, on_finished: RunFinishedCallback
    ) -> None:
        """Run the deployment run's rollouts one after another on the control thread."""
        with self._command():
            rig = self._require(RuntimeState.idle)
            self.adapters.rollout_check(rig, request)  # before the state changes or the run is marked
            ro = _Rollouts(request=request, stop=StopSignal())
            with self._state_lock:
                self._rollouts = ro
                self._state = RuntimeState.rollout
                self._message = f"deployment run {request.run_id}"
            th = threading.Thread(
                target=self._run_rollouts, args=(ro, on_rollout, on_finished), name="farm-rollouts", daemon=True
            )
            ro.thread = th
            self._emit("state", state=str(RuntimeState.rollout), message=self._message)
            th.start()

    def _run_rollouts(self, ro: _Rollouts, on_rollout: RolloutCallback, on_finished: RunFinishedCallback) -> None:
        rig = self.rig
        assert rig is not None
        status, error = "completed", None
        try:
            for i in range(ro.request.n_rollouts):
                if ro.stop.is_set():
                    status = "stopped"
                    break
                ro.index = i
                try:
                    result = self.adapters.rollout(rig, ro.request, i, ro.stop)
                except RolloutNotStartedError:
                    break  # stopped while it waited for the operator: nothing to report
                on_rollout(result)
                self._emit("rollout", run_id=ro.request.run_id, index=i, success=result.success)
            if ro.stop.is_set():
                status = "stopped"
        except Exception as err:
            log.exception("deployment run %s failed", ro.request.run_id)
            status, error = "failed", str(err)
        with self._state_lock:
            self._rollouts = None
            back_to_idle = self._state == RuntimeState.rollout
            if back_to_idle:
                self._state = RuntimeState.idle
                self._message = None
        try:
            on_finished(ro.request.run_id, status, error)
        except Exception:
            log.exception("run finished callback failed")
        if back_to_idle:
            self._emit("state", state=str(RuntimeState.idle), message=None)

    def stop_rollouts(self, run_id: int | None = None) -> None:
        """Ask the running deployment run to stop after the current step (the arm holds its pose)."""
        with self._state_lock:
            ro = self._rollouts
        if ro is None or (run_id is not None and ro.request.run_id != run_id):
            raise ConflictError("no deployment run is executing" + (f" as run {run_id}" if run_id else ""))
        ro.stop.set()
        if ro.thread is not None:
            ro.thread.join(timeout=30.0)
