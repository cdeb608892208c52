"""The viser live view: the rig in 3D, wrist and tactile images, force channels, a force/width plot, the
controller mode, and hand controls (transform gizmo, nudge buttons, width and force) for recording in
simulation.

It runs its own viser server (its own port, loopback by default) and threads of its own:

* ``live-images`` sends each new wrist-camera frame (downscaled to ``wrist_display_width_px``), the 3D
  scene (at ``scene_rate_hz``) and the plot and status text (at ``plot_rate_hz``);
* ``live-force`` sends each new tactile frame and its force distribution (FEATS through
  :class:`farm_core.force.pipeline.TactileForcePipeline`, or the simulator's ground-truth grid while no
  FEATS weights exist or while they load) as three colour-mapped channel images and, under hand control,
  steps the dual-mode gripper controller with the estimate;
* ``live-feats`` loads the FEATS pipeline once in the background (importing torch and tracing the network
  take seconds) and re-checks for the weights file every ``weights_poll_s`` while it is missing;
  ``feats_workers`` ``live-feats-run`` threads then estimate the force of the tactile frames in capture
  order, each frame waiting at most ``feats_max_wait_s`` for a free worker (while they keep up on average;
  else only the newest frame waits) before a newer one takes its place
  (:class:`app.live.frame_backlog.FrameBacklog`), and show the estimates in capture order (a slow
  estimator skips frames, counted in ``feats_skipped``, and never holds up the tactile image).

With ``thread_nice`` > 0 these threads run that many nice steps below the thread that made the view, so that
on busy cores the simulation (and a recorder) come first. The image threads wait on the camera and the tactile
sensor for their next frame (``Device.read``: always the newest frame, never a backlog); everything else is
read with ``read_latest``, and the simulation's lock is waited for at most ``world_lock_timeout_s``. An image
equal to the last one sent is not encoded again; it is sent again (its encoding reused) only with
``resend_unchanged``, the default. While no browser is connected the threads only look
for one every ``idle_poll_s``. The view commands the rig only while a person has switched on hand control on a
simulated rig and the runtime is idle or recording a person's episode (no scripted operator, no rollout, no
e-stop).
"""

from __future__ import annotations

import contextlib
import importlib.util
import logging
import math
import os
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple, Protocol

import cv2
import mujoco
import numpy as np
import numpy.typing as npt
import viser

from app.live.colormap import ForceDisplayRanges, colorize_grid
from app.live.frame_backlog import FrameBacklog
from app.live.scene import MujocoScene, SceneConfig
from farm_core.clock import Clock
from farm_core.control.dual_mode import DualModeController
from farm_core.devices.samples import TactileFrame
from farm_core.errors import FarmError
from farm_core.rig import Rig

log = logging.getLogger(__name__)


#: the image streams the view sends, in order
IMAGE_STREAMS = ("wrist", "tactile", "shear_x", "shear_y", "normal_z")
#: runtime states in which hand control may command the rig
HAND_STATES = ("idle", "recording")


def default_feats_weights() -> Path:
    """The shipped sim-trained FEATS weights (``farm_core.force.estimator.SIM_WEIGHTS``), found without
    importing torch."""
    spec = importlib.util.find_spec("farm_core.force")
    assert spec is not None and spec.submodule_search_locations is not None
    return Path(next(iter(spec.submodule_search_locations))) / "weights" / "sim_feats.safetensors"


class RuntimeView(Protocol):
    """What the live view needs of the lab runtime (``app.services.lab_runtime.LabRuntime`` has it).

    Optional, used when present: ``subscribe(listener) -> unsubscribe`` (runtime events, see
    ``LabRuntime.subscribe``) and ``active_rig() -> Rig | None``, the rig the current activity drives when
    that is not ``rig`` (a scripted expert's or a rollout's own simulated task world); the view then shows
    that rig while the activity lasts.
    """

    rig: Rig | None

    def snapshot(self) -> Any: ...


@dataclass(frozen=True)
class IdleSnapshot:
    """The runtime snapshot of :class:`RigOnlyRuntime`."""

    state: str = "idle"
    message: str | None = None
    operator_running: bool = False


class RigOnlyRuntime:
    """A bare rig seen as an idle lab runtime: the live view of a rig without the lab (``farm bench
    stream``, a rig on a workbench; None: no rig yet)."""

    def __init__(self, rig: Rig | None) -> None:
        self.rig: Rig | None = rig

    def snapshot(self) -> IdleSnapshot:
        return IdleSnapshot()


@dataclass(frozen=True)
class LiveViewConfig:
    """Rates, sizes and limits of the live view (rates in Hz, times in s)."""

    host: str = "127.0.0.1"
    port: int = 8080
    scene_rate_hz: float = 20.0
    plot_rate_hz: float = 5.0
    #: how often the threads look for a browser while none is connected
    idle_poll_s: float = 0.5
    plot_window_s: float = 10.0
    max_sample_age_s: float = 1.0
    #: how long the image thread waits for the simulation's lock to read body poses (skips the update after)
    world_lock_timeout_s: float = 0.005
    #: the wrist image is downscaled to this width before it is sent (the panel is narrower)
    wrist_display_width_px: int = 424
    wrist_jpeg_quality: int = 80
    tactile_jpeg_quality: int = 85
    #: every new sample updates its image stream, also when the image equals the one shown (as a video
    #: stream does; the encoded image is reused), so a stalled stream and a constant picture can be told
    #: apart and every stream runs at its sensor's rate; off, a browser decodes only what changed, which a
    #: 2-core machine with software WebGL needs for the dashboard with the view embedded
    #: (``FARM_LIVE_RESEND_UNCHANGED=false``; the suite's browser tests run so)
    resend_unchanged: bool = True
    #: nice increment of the view's own threads (images, force, FEATS runs), so that on busy cores the
    #: rig's simulation and a recorder come first; 0 by default: on the 2-core machine, 5 raised the
    #: simulated tactile rate by ~0.7 Hz but cost the force streams ~1 fps and ~15 ms p95 (bench stream)
    thread_nice: int = 0
    #: send a sample's images to the browsers at once instead of in viser's next message window (which
    #: waits up to 1/60 s after the last one went out): less latency from capture, and fewer images
    #: replaced by the next one before they went out
    flush_images: bool = True
    force_ranges: ForceDisplayRanges = field(default_factory=ForceDisplayRanges)
    #: FEATS weights for the force estimate (None: the shipped sim-trained ones, see default_feats_weights)
    feats_weights: Path | None = None
    #: load the FEATS pipeline at all (False: always show the simulator's ground truth)
    use_feats: bool = True
    #: CPU threads of the view's FEATS estimator (None: farm_core.force.estimator.default_threads())
    feats_threads: int | None = None
    #: torch device of the view's FEATS estimator (``Settings.feats_device``; None: farm_core's default,
    #: see farm_core.force.estimator.feats_device)
    feats_device: str | None = None
    #: tactile frames estimated at once (each worker takes the newest frame when it is free; the estimator
    #: runs as many at once as it was built for, see default_parallel_frames); 1 by default: on the 2-core
    #: machine two workers took the simulation's core without delivering more force images (bench stream)
    feats_workers: int = 1
    #: how long a tactile frame may wait for a free FEATS worker before a newer frame takes its place, while
    #: the workers keep up on average (else only the newest frame waits): a little over one 25 Hz period, so
    #: that one estimate that took up to two periods on a busy core is caught up by the next ones instead
    #: of costing a frame
    feats_max_wait_s: float = 0.05
    weights_poll_s: float = 10.0
    #: hand control: nudge step of the buttons, slider ranges
    nudge_step_m: float = 0.005
    width_slider_max_mm: float = 90.0
    force_slider_min_n: float = -20.0
    #: initial viewpoint of the 3D scene (world frame, z up)
    camera_position_m: tuple[float, float, float] = (0.78, -0.42, 0.42)
    camera_look_at_m: tuple[float, float, float] = (0.45, 0.0, 0.16)
    camera_up: tuple[float, float, float] = (0.0, 0.0, 1.0)
    scene: SceneConfig = field(default_factory=SceneConfig)


class SentImage(NamedTuple):
    """One image update the view queued for its browsers."""

    #: when it was queued (host monotonic ns; taken before its image was encoded)
    sent_ns: int
    #: when its sample was captured, on the host clock: the sample's age on the device clock at sending,
    #: subtracted from ``sent_ns``
    capture_host_ns: int
    #: when its sample was captured, on the device's own clock (the sample's ``t_ns``)
    capture_device_ns: int
    #: ``hash()`` of the encoded image bytes the update carries, so a client in this process can tell which
    #: update it received (equal images have equal keys)
    key: int


@dataclass
class StreamStats:
    """Per image stream: updates sent, and the recent ones (:class:`SentImage`); ``unchanged``: the new
    samples whose image equalled the one last sent, so the browser already showed it and nothing was sent,
    as (when that was found, host monotonic ns; the sample's capture on the device clock, ns)."""

    sent: int = 0
    sends: deque[SentImage] = field(default_factory=lambda: deque(maxlen=4096))
    unchanged: deque[tuple[int, int]] = field(default_factory=lambda: deque(maxlen=4096))


@dataclass(frozen=True)
class ForceSource:
    """Where the force shown comes from: ``kind`` ``feats`` | ``ground truth`` | ``none``, and why."""

    kind: str
    detail: str


def T_to_wxyz_pos(T: npt.NDArray[np.float64]) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    """(wxyz unit quaternion, position m) of a 4x4 pose."""
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, np.ascontiguousarray(T[:3, :3], dtype=np.float64).reshape(9))
    return q, np.array(T[:3, 3], dtype=np.float64)


def wxyz_pos_to_T(wxyz: npt.ArrayLike, pos: npt.ArrayLike) -> npt.NDArray[np.float64]:
    """4x4 pose of a (wxyz quaternion, position m) pair; the quaternion is normalised first."""
    q = np.asarray(wxyz, dtype=np.float64)
    q = q / max(float(np.linalg.norm(q)), 1e-12)
    R = np.zeros(9)
    mujoco.mju_quat2Mat(R, q)
    T = np.eye(4)
    T[:3, :3] = R.reshape(3, 3)
    T[:3, 3] = np.asarray(pos, dtype=np.float64)
    return T


class LiveView:
    """One viser server showing one lab runtime; ``close()`` stops it.

    ``force_pipeline`` overrides the FEATS pipeline (anything callable on a TactileFrame returning an
    object with ``estimate.grid_n`` and ``normal_force_n``).
    """

    def __init__(self, runtime: RuntimeView, config: LiveViewConfig | None = None, force_pipeline: Any = None) -> None:
        self.runtime = runtime
        self.config = config or LiveViewConfig()
        self.server = viser.ViserServer(host=self.config.host, port=self.config.port, label="FARM Lab", verbose=False)
        self._stop = threading.Event()
        self._wake = threading.Event()  # a client connected, or the runtime changed
        self._lock = threading.Lock()
        #: serialises the hand-control callbacks, which viser runs concurrently on its worker pool: each
        #: reads the controls and sends its command as one step, so an older gizmo pose or a stale toggle
        #: never lands after a newer one (re-entrant: switching the box off from inside runs the toggle)
        self._hand_cmd_lock = threading.RLock()
        self.stats: dict[str, StreamStats] = {k: StreamStats() for k in IMAGE_STREAMS}
        self._plot: deque[tuple[float, float, float, float]] = deque()
        self._t0 = time.monotonic()
        self._scene: MujocoScene | None = None
        self._scene_rig: Rig | None = None
        self.scene_skips = 0
        self._controller: DualModeController | None = None
        self._controller_rig: Rig | None = None
        self._last_pushed: dict[str, npt.NDArray[Any]] = {}
        self._last_width_mm = 0.0
        self._last_fz = 0.0
        self._last_grid: npt.NDArray[np.float64] | None = None
        # FEATS
        self._pipeline: Any = force_pipeline
        self._pipeline_given = force_pipeline is not None
        #: pipelines for tactile sensors with their own marker reference, by the reference's digest (a
        #: pipeline that failed to build: the loaded one, which reads shear against the shipped pattern)
        self._sensor_pipelines: dict[str, Any] = {}
        self._pipeline_lock = threading.Lock()
        self._sensor_build_lock = threading.Lock()
        self._loader: threading.Thread | None = None
        self._feats_backlog: FrameBacklog[tuple[Rig, TactileFrame]] = FrameBacklog(
            round(self.config.feats_max_wait_s * 1e9), max(1, self.config.feats_workers)
        )
        self._feats_threads_lock = threading.Lock()
        #: estimates finished after a newer frame had been shown (counted under ``_apply_lock``)
        self._skipped_late = 0
        self._feats_threads: list[threading.Thread] = []
        #: estimates sent and the controller stepped in capture order, the newest frame's last
        self._apply_lock = threading.Lock()
        #: the rig and capture time of the frame shown last (a rig of another activity has its own clock)
        self._applied: tuple[Rig, int] | None = None
        weights = self.config.feats_weights or default_feats_weights()
        self._weights = weights
        if force_pipeline is not None:
            self.force_source = ForceSource("feats", "FEATS estimate (pipeline given)")
        elif not self.config.use_feats:
            self.force_source = ForceSource("ground truth", "simulator ground truth (FEATS switched off)")
        else:
            self.force_source = ForceSource("ground truth", "simulator ground truth while FEATS loads")
        self._build_gui()
        self.server.on_client_connect(lambda _c: self._wake.set())
        self.server.on_client_disconnect(lambda _c: self._on_client_gone())
        unsubscribe = getattr(runtime, "subscribe", None)
        self._unsubscribe = unsubscribe(self._on_runtime_event) if callable(unsubscribe) else None
        self._threads = [
            threading.Thread(target=self._image_loop, name="live-images", daemon=True),
            threading.Thread(target=self._force_loop, name="live-force", daemon=True),
        ]
        for th in self._threads:
            th.start()

    @property
    def port(self) -> int:
        return int(self.server.get_port())

    @property
    def url(self) -> str:
        host = self.config.host if self.config.host not in ("0.0.0.0", "::") else "127.0.0.1"
        return f"http://{host}:{self.port}/"

    def n_clients(self) -> int:
        return len(self.server.get_clients())

    def image_handles(self) -> dict[str, viser.GuiImageHandle]:
        """The GUI image of each of :data:`IMAGE_STREAMS` (their uuids identify the streams on the wire)."""
        return {
            "wrist": self._wrist,
            "tactile": self._tactile,
            "shear_x": self._fx,
            "shear_y": self._fy,
            "normal_z": self._fz,
        }

    def control_ids(self) -> dict[str, str]:
        """Wire ids of the hand controls, as a browser addresses them: GUI uuids of ``hand`` (checkbox),
        ``nudge`` (button group), ``width_mm`` and ``force_n`` (sliders), and the scene name of ``gizmo``."""
        return {
            "hand": self._hand._impl.uuid,
            "nudge": self._nudge._impl.uuid,
            "width_mm": self._width._impl.uuid,
            "force_n": self._force._impl.uuid,
            "gizmo": self._gizmo.name,
        }

    # -- GUI --------------------------------------------------------------------------------------
    def _build_gui(self) -> None:
        cfg = self.config
        cam = self.server.initial_camera
        cam.up = np.array(cfg.camera_up)
        cam.position = np.array(cfg.camera_position_m)
        cam.look_at = np.array(cfg.camera_look_at_m)
        self.server.scene.set_up_direction("+z")
        self.server.scene.add_grid(
            "/grid", width=0.6, height=0.6, cell_size=0.05, position=(cfg.camera_look_at_m[0], 0.0, 0.0005)
        )
        gui = self.server.gui
        self._state_md = gui.add_markdown("**rig**: starting")
        self._mode_md = gui.add_markdown("**gripper mode**: -")
        self._force_md = gui.add_markdown(f"**force**: {self.force_source.detail}")
        with gui.add_folder("Wrist camera"):
            self._wrist = gui.add_image(
                np.zeros((48, 64, 3), np.uint8), format="jpeg", jpeg_quality=cfg.wrist_jpeg_quality
            )
        with gui.add_folder("Tactile"):
            self._tactile = gui.add_image(
                np.zeros((48, 64, 3), np.uint8), format="jpeg", jpeg_quality=cfg.tactile_jpeg_quality
            )
        r = cfg.force_ranges
        with gui.add_folder("Force distribution (shear x, shear y, normal z)"):
            blank = np.zeros((24 * r.upscale, 32 * r.upscale, 3), np.uint8)
            self._fx = gui.add_image(blank, label=f"shear x (±{r.shear_abs_n:g} N/cell)", format="png")
            self._fy = gui.add_image(blank, label=f"shear y (±{r.shear_abs_n:g} N/cell)", format="png")
            self._fz = gui.add_image(blank, label=f"normal z ({r.normal_min_n:g}..0 N/cell)", format="png")
        with gui.add_folder("Grip force and width"):
            empty = np.zeros(1)
            self._uplot = gui.add_uplot(
                data=(empty, empty, empty, empty),
                series=(
                    viser.uplot.Series(label="t (s)"),
                    viser.uplot.Series(label="target force (N)", stroke="red", width=2, scale="N"),
                    viser.uplot.Series(label="estimated force (N)", stroke="blue", width=2, scale="N"),
                    viser.uplot.Series(label="width (mm)", stroke="green", width=2, scale="mm"),
                ),
                scales={
                    "x": viser.uplot.Scale(time=False, auto=True),
                    "N": viser.uplot.Scale(auto=True),
                    "mm": viser.uplot.Scale(auto=True),
                },
                axes=(
                    viser.uplot.Axis(),
                    viser.uplot.Axis(scale="N", label="force (N)"),
                    viser.uplot.Axis(scale="mm", side=1, label="width (mm)"),
                ),
                aspect=1.6,
            )
        with gui.add_folder("Hand control (simulated rig)"):
            self._hand = gui.add_checkbox("move the gripper by hand", initial_value=False)
            self._nudge = gui.add_button_group(
                f"nudge ({cfg.nudge_step_m * 1000:g} mm)", options=("x-", "x+", "y-", "y+", "z-", "z+")
            )
            self._width = gui.add_slider(
                "target width (mm)", min=0.0, max=cfg.width_slider_max_mm, step=0.5, initial_value=80.0
            )
            self._force = gui.add_slider(
                "target force (N)", min=cfg.force_slider_min_n, max=0.0, step=0.1, initial_value=0.0
            )
            self._hand_md = gui.add_markdown("off: switch on to drag the gizmo in the 3D view")
        self._gizmo = self.server.scene.add_transform_controls("/hand/target", scale=0.12, visible=False)
        self._target_frame = self.server.scene.add_frame("/target", axes_length=0.05, axes_radius=0.002)
        self._hand.on_update(lambda _: self._on_hand_toggle())
        self._gizmo.on_update(lambda _: self._on_gizmo())
        self._nudge.on_click(lambda ev: self._on_nudge(str(ev.target.value)))
        self._width.on_update(lambda _: self._on_grip_targets())
        self._force.on_update(lambda _: self._on_grip_targets())

    # -- hand control -----------------------------------------------------------------------------
    @property
    def hand_control(self) -> bool:
        """Whether hand control is on: the checkbox is ticked and the session is set up (gizmo placed at the
        gripper, controller running); a browser shows the gizmo from then on."""
        with self._lock:
            ready = self._controller is not None
        return bool(self._hand.value) and ready

    def hand_blocked_reason(self) -> str | None:
        """None when hand control may command the rig, else why it may not."""
        rig = self.runtime.rig
        if rig is None or rig.arm is None or rig.gripper is None:
            return "no arm/gripper on this rig"
        if not rig.is_sim:
            return "hand control drives the simulated rig only (on the real rig, move the hand-held gripper)"
        if not (rig.arm.connected and rig.gripper.connected):
            return "the rig is not connected"
        snap = self.runtime.snapshot()
        state = str(getattr(snap, "state", ""))
        if state not in HAND_STATES:
            return f"the rig is {state}" + (" (reset it first)" if state == "estopped" else "")
        if getattr(snap, "operator_running", False):
            return "the scripted expert is demonstrating"
        return None

    def _set_hand_off(self, message: str) -> None:
        self._hand_md.content = message
        if self._hand.value:
            self._hand.value = False  # type: ignore[misc]  # runs _on_hand_toggle with False

    def _on_hand_toggle(self) -> None:
        with self._hand_cmd_lock:
            self._toggle_hand()

    def _toggle_hand(self) -> None:
        if not self._hand.value:
            self._gizmo.visible = False
            with self._lock:
                self._controller = None
                self._controller_rig = None
            if not str(self._hand_md.content).startswith("hand control"):
                self._hand_md.content = "off: switch on to drag the gizmo in the 3D view"
            return
        reason = self.hand_blocked_reason()
        rig = self.runtime.rig
        if reason is not None or rig is None or rig.arm is None or rig.gripper is None:
            self._set_hand_off(f"hand control unavailable: {reason}")
            return
        try:
            wxyz, pos = T_to_wxyz_pos(rig.arm.current_pose())
        except FarmError as err:
            self._set_hand_off(f"hand control unavailable: {err}")
            return
        if not self._hand.value:  # switched off again while the pose was read: that came later, it stands
            return
        self._gizmo.wxyz, self._gizmo.position = wxyz, pos
        self._gizmo.visible = True
        with contextlib.suppress(FarmError):
            self._width.value = round(2.0 * 1000.0 * rig.gripper.width(), 0) / 2.0  # type: ignore[misc]
        with self._lock:
            self._controller = DualModeController(rig.gripper)
            self._controller_rig = rig
        self._on_grip_targets()
        self._hand_md.content = "on: drag the gizmo (or nudge); the sliders set the grip width and force"
        self._wake.set()

    def _send_arm_target(self, T: npt.NDArray[np.float64]) -> bool:
        rig = self.runtime.rig
        if not self.hand_control or rig is None or rig.arm is None:
            return False
        if (reason := self.hand_blocked_reason()) is not None:
            self._set_hand_off(f"hand control stopped: {reason}")
            return False
        try:
            rig.arm.send_target(T)
        except FarmError as err:
            self._hand_md.content = f"target refused: {err}"
            return False
        return True

    def _on_gizmo(self) -> None:
        with self._hand_cmd_lock:  # the gizmo's pose as it is now, not as it was when the event came
            self._send_arm_target(wxyz_pos_to_T(self._gizmo.wxyz, self._gizmo.position))

    def _on_nudge(self, option: str) -> None:
        if len(option) != 2 or option[0] not in "xyz" or option[1] not in "+-":
            return
        with self._hand_cmd_lock:  # two quick clicks make two steps
            if not self.hand_control:
                return
            pos = np.array(self._gizmo.position, dtype=np.float64)
            pos["xyz".index(option[0])] += self.config.nudge_step_m * (1.0 if option[1] == "+" else -1.0)
            if self._send_arm_target(wxyz_pos_to_T(self._gizmo.wxyz, pos)):
                self._gizmo.position = pos

    def _on_grip_targets(self) -> None:
        with self._lock:
            controller = self._controller
        if controller is not None:
            controller.set_target(float(self._width.value) / 1000.0, float(self._force.value))
            self._wake.set()

    def _on_client_gone(self) -> None:
        if self._hand.value and not self.server.get_clients():
            self._set_hand_off("hand control switched off: the last browser left")

    def _on_runtime_event(self, event: Any) -> None:
        kind = getattr(event, "kind", "")
        if kind in ("estop", "state", "operator") and self._hand.value:
            # off the runtime's thread: hand_blocked_reason takes a snapshot
            threading.Thread(target=self._check_hand, name="live-hand-check", daemon=True).start()
        self._wake.set()

    def _check_hand(self) -> None:
        if self._hand.value and (reason := self.hand_blocked_reason()) is not None:
            self._set_hand_off(f"hand control stopped: {reason}")

    # -- the threads --------------------------------------------------------------------------------
    def _idle(self) -> bool:
        """True (after waiting ``idle_poll_s``) when no browser is connected and hand control is off."""
        self._wake.clear()  # before looking: a client that connects from here on wakes the wait below
        if self.server.get_clients() or self._hand.value:
            return False
        self._wake.wait(self.config.idle_poll_s)
        return True

    def _deprioritise(self) -> None:
        """Lower the calling thread's scheduling priority by ``config.thread_nice`` (Linux: per thread)."""
        if self.config.thread_nice <= 0:
            return
        with contextlib.suppress(AttributeError, OSError):
            tid = threading.get_native_id()
            os.setpriority(os.PRIO_PROCESS, tid, os.getpriority(os.PRIO_PROCESS, tid) + self.config.thread_nice)

    def _image_loop(self) -> None:
        self._deprioritise()
        cfg = self.config
        next_scene = next_plot = 0.0
        while not self._stop.is_set():
            if self._idle():
                next_scene = next_plot = 0.0  # a new client gets everything at once
                continue
            try:
                # wait for the next camera frame, but not past the next scene or plot update
                wait_s = min(max(min(next_scene, next_plot) - time.monotonic(), 0.0), 1.0 / cfg.scene_rate_hz)
                self._update_wrist(wait_s)
                now = time.monotonic()
                if now >= next_scene:
                    self._update_scene()
                    next_scene = now + 1.0 / cfg.scene_rate_hz
                if now >= next_plot:
                    self._update_plot_and_status()
                    next_plot = now + 1.0 / cfg.plot_rate_hz
            except Exception:
                log.exception("live view update failed")
                self._stop.wait(1.0)

    def _force_loop(self) -> None:
        self._deprioritise()
        while not self._stop.is_set():
            if self._idle():
                continue
            rig = self.display_rig()
            tac = rig.tactile if rig is not None else None
            if tac is None or not tac.connected:
                self._stop.wait(self.config.idle_poll_s)
                continue
            try:
                frame = tac.read(timeout_s=0.5)
            except FarmError:
                continue  # not streaming (yet); read() waited already
            try:
                self._update_force(rig, frame)
            except Exception:
                log.exception("live view force update failed")
                self._stop.wait(1.0)

    @property
    def feats_skipped(self) -> int:
        """Tactile frames FEATS had no time for: a newer frame took the place of a waiting one (after
        ``feats_max_wait_s`` while the workers keep up on average, at once while they do not), or a worker
        finished a frame after a newer one had been shown."""
        return self._feats_backlog.dropped + self._skipped_late

    # -- reading samples ------------------------------------------------------------------------------
    def display_rig(self) -> Rig | None:
        """The rig shown: the current activity's own rig where the runtime names one, else the runtime's."""
        active = getattr(self.runtime, "active_rig", None)
        if callable(active):
            with contextlib.suppress(Exception):
                rig = active()
                if rig is not None:
                    return rig
        return self.runtime.rig

    def _push(
        self, handle: viser.GuiImageHandle, stream: str, img: npt.NDArray[Any], capture_ns: int, clock: Clock
    ) -> bool:
        """Send ``img``, captured at ``capture_ns`` on ``clock`` (the rig's), on ``stream``; with
        ``resend_unchanged`` off, not when it equals the last one sent."""
        # both clocks read together, before the update is queued: viser's loop may deliver it before the
        # setter returns
        now_ns, queued_ns = clock.now_ns(), time.monotonic_ns()
        last = self._last_pushed.get(stream)
        unchanged = last is not None and last.shape == img.shape and np.array_equal(last, img)
        if not unchanged:
            shown = handle._data
            handle.image = img
            self._last_pushed[stream] = img
            # viser queues nothing when the encoding equals the one shown (a JPEG can absorb a change of a
            # few grey levels): the browser shows this sample already
            unchanged = handle._data == shown
        if unchanged:
            if not self.config.resend_unchanged:
                self._mark_unchanged(stream, capture_ns)
                return False
            handle._queue_update("_data", handle._data)  # the same bytes again, as a video stream repeats a frame
        st = self.stats[stream]
        key = hash(handle._data)
        with self._lock:
            st.sent += 1
            st.sends.append(SentImage(queued_ns, queued_ns - max(0, now_ns - capture_ns), capture_ns, key))
        return True

    def _flush(self) -> None:
        """Send what is queued now (see ``LiveViewConfig.flush_images``)."""
        if self.config.flush_images:
            self.server.flush()

    def _mark_unchanged(self, stream: str, capture_ns: int) -> None:
        with self._lock:
            self.stats[stream].unchanged.append((time.monotonic_ns(), capture_ns))

    def _update_wrist(self, wait_s: float) -> None:
        """Send the next wrist-camera frame, waiting up to ``wait_s`` for it (the display width at most)."""
        rig = self.display_rig()
        cam_dev = rig.camera if rig is not None else None
        if rig is None or cam_dev is None or not cam_dev.connected:
            self._stop.wait(wait_s)
            return
        try:
            cam = cam_dev.read(timeout_s=max(wait_s, 0.001))
        except FarmError:
            return  # no new frame in time (read waited already)
        img: npt.NDArray[Any] = cam.image
        w = self.config.wrist_display_width_px
        if img.shape[1] > w:
            img = cv2.resize(img, (w, round(img.shape[0] * w / img.shape[1])), interpolation=cv2.INTER_AREA)
        if self._push(self._wrist, "wrist", img, cam.t_ns, rig.clock):
            self._flush()

    # -- force ------------------------------------------------------------------------------------------
    def _ensure_loader(self) -> None:
        if self._pipeline is not None or not self.config.use_feats:
            return
        if self._loader is None or not self._loader.is_alive():
            self._loader = threading.Thread(target=self._load_feats, name="live-feats", daemon=True)
            self._loader.start()

    def _load_feats(self) -> None:
        """Build the FEATS pipeline (once the weights exist), warm it up, then hand it to the force thread."""
        failed_mtime: float | None = None
        while not self._stop.is_set() and self._pipeline is None:
            w = self._weights
            if not w.is_file():
                self.force_source = ForceSource(
                    "ground truth", f"simulator ground truth: no FEATS weights yet ({w.name} not trained)"
                )
            elif failed_mtime != w.stat().st_mtime:
                mtime = w.stat().st_mtime
                try:
                    from farm_core.force.estimator import shared_estimator
                    from farm_core.force.pipeline import TactileForcePipeline

                    # the recorder's estimator too: built (and warmed up) once per process
                    pipe = TactileForcePipeline(
                        shared_estimator(w, threads=self.config.feats_threads, device=self.config.feats_device)
                    )
                except Exception as err:  # a broken estimator must not stop the view
                    log.warning("live view shows ground-truth force: FEATS failed to load from %s: %s", w, err)
                    failed_mtime = mtime
                    self.force_source = ForceSource("ground truth", f"simulator ground truth: FEATS failed ({err})")
                else:
                    with self._pipeline_lock:
                        self._pipeline = pipe
                    dev = pipe.estimator.device.type
                    self.force_source = ForceSource("feats", f"FEATS estimate ({w.name}, {dev})")
                    log.info("live view: FEATS force estimate from %s on %s", w, dev)
                    return
            self._stop.wait(self.config.weights_poll_s)

    @property
    def feats_pipeline(self) -> Any:
        """The loaded FEATS pipeline (None while it loads or without FEATS)."""
        with self._pipeline_lock:
            return self._pipeline

    def _pipeline_for(self, rig: Rig | None) -> Any:
        """The FEATS pipeline for ``rig``'s tactile sensor (None while FEATS loads): the loaded one, or, for
        a sensor with its own marker reference and weights with a marker shear, the shared estimator
        registered to that pattern. That one is built on first use on the caller's thread (the FEATS thread:
        seconds, while newer frames replace the waiting one); if it fails, the loaded pipeline is used and
        ``force_source`` says so."""
        with self._pipeline_lock:
            pipe = self._pipeline
        reference = getattr(rig.tactile, "marker_reference", None) if rig is not None else None
        if pipe is None or reference is None or self._pipeline_given or pipe.estimator.shear is None:
            return pipe
        if pipe.estimator.marker_reference_digest == reference.digest:
            return pipe
        with self._pipeline_lock:
            own = self._sensor_pipelines.get(reference.digest)
        if own is None:
            with self._sensor_build_lock:  # one build per sensor, whichever FEATS worker asks first
                with self._pipeline_lock:
                    own = self._sensor_pipelines.get(reference.digest)
                if own is None:
                    own = self._build_sensor_pipeline(pipe, reference)
                    with self._pipeline_lock:
                        self._sensor_pipelines[reference.digest] = own
        return own

    def _build_sensor_pipeline(self, pipe: Any, reference: Any) -> Any:
        """The shared estimator registered to ``reference``, or ``pipe`` (and ``force_source`` says why)."""
        from farm_core.force.estimator import shared_estimator
        from farm_core.force.pipeline import TactileForcePipeline

        try:
            est = shared_estimator(
                self._weights,
                threads=self.config.feats_threads,
                marker_reference=reference,
                device=self.config.feats_device,
            )
            return TactileForcePipeline(est)
        except Exception as err:  # the shipped pattern's shear beats no force at all
            log.warning("live view: FEATS with the sensor's marker reference failed (%s): shipped one used", err)
            self.force_source = ForceSource(
                "feats", f"FEATS estimate ({self._weights.name}; the sensor's marker reference failed: {err})"
            )
            return pipe

    def force_of(
        self, frame: TactileFrame, rig: Rig | None = None
    ) -> tuple[npt.NDArray[np.float64] | None, float | None, str]:
        """Force grid (3x24x32, N per cell, normal negative when pressing), total normal force (N) and the
        source (``feats`` | ``ground truth`` | ``none``) for one tactile frame of ``rig`` (runs FEATS on the
        caller's thread when it is loaded, registered to the rig's tactile marker reference if it has one)."""
        return self._force_with(self._pipeline_for(rig), frame)

    @staticmethod
    def _force_with(pipe: Any, frame: TactileFrame) -> tuple[npt.NDArray[np.float64] | None, float | None, str]:
        """:meth:`force_of` with the pipeline already picked (None: FEATS not loaded)."""
        if pipe is not None and frame.image is not None:
            tf = pipe(frame)
            return np.asarray(tf.estimate.grid_n, dtype=np.float64), float(tf.normal_force_n), "feats"
        if frame.grid_gt_n is not None:
            grid = np.asarray(frame.grid_gt_n, dtype=np.float64)
            return grid, float(grid[2].sum()), "ground truth"
        return None, None, "none"

    def _update_force(self, rig: Rig | None, frame: TactileFrame) -> None:
        """Send the tactile image at once; the force from the ground truth inline, or from FEATS on the
        ``live-feats-run`` thread (newest frame only: a slow estimator never holds up the tactile image)."""
        if rig is None:
            return
        image = frame.image if self.server.get_clients() else None
        if image is not None and self._push(self._tactile, "tactile", image, frame.t_ns, rig.clock):
            self._flush()
        self._ensure_loader()
        with self._pipeline_lock:
            pipe = self._pipeline
        if pipe is not None and frame.image is not None:
            self._queue_estimate(rig, frame)
            return
        grid, fz, source = self.force_of(frame, rig)
        self._apply_in_order(rig, frame, grid, fz, source)

    def _queue_estimate(self, rig: Rig, frame: TactileFrame) -> None:
        """Hand ``frame`` of ``rig`` to the ``live-feats-run`` workers (started on first use)."""
        self._feats_backlog.put((rig, frame), time.monotonic_ns())
        with self._feats_threads_lock:
            while not self._stop.is_set() and len(self._feats_threads) < self._feats_backlog.workers:
                th = threading.Thread(target=self._feats_loop, name="live-feats-run", daemon=True)
                self._feats_threads.append(th)
                th.start()

    def _apply_in_order(
        self,
        rig: Rig,
        frame: TactileFrame,
        grid: npt.NDArray[np.float64] | None,
        fz: float | None,
        source: str,
    ) -> None:
        """:meth:`_apply_force`, unless a newer frame was shown meanwhile (then the frame counts as skipped)."""
        with self._apply_lock:
            if self._applied is not None and self._applied[0] is rig and frame.t_ns <= self._applied[1]:
                self._skipped_late += 1
                return
            self._applied = (rig, frame.t_ns)
            self._apply_force(rig, frame, grid, fz, source)

    def _feats_loop(self) -> None:
        self._deprioritise()
        while not self._stop.is_set():
            if not self._feats_backlog.wait(0.5, self._stop) or self._stop.is_set():
                continue
            job = self._feats_backlog.take(time.monotonic_ns())
            if job is None:  # another worker took it
                continue
            rig, frame = job
            try:
                # a sensor's own pipeline is built on first use (seconds): not an estimate's time
                pipe = self._pipeline_for(rig)
                t0 = time.monotonic_ns()
                grid, fz, source = self._force_with(pipe, frame)
                self._feats_backlog.done(time.monotonic_ns() - t0)
                self._apply_in_order(rig, frame, grid, fz, source)
            except Exception:
                log.exception("live view FEATS update failed")
                self._stop.wait(1.0)

    def _apply_force(
        self,
        rig: Rig,
        frame: TactileFrame,
        grid: npt.NDArray[np.float64] | None,
        fz: float | None,
        source: str,
    ) -> None:
        """Send the force images of ``frame``, step the hand controller with ``fz``, extend the plot."""
        if grid is None or fz is None:
            if source == "none":
                self.force_source = ForceSource("none", "no force: the frame has neither an image nor ground truth")
            return
        self._last_fz = fz
        last = self._last_grid
        if self.server.get_clients():
            if self.config.resend_unchanged or last is None or not np.array_equal(last, grid):
                self._last_grid = grid
                sx, sy, nz = colorize_grid(grid, self.config.force_ranges)
                for handle, name, img in (
                    (self._fx, "shear_x", sx),
                    (self._fy, "shear_y", sy),
                    (self._fz, "normal_z", nz),
                ):
                    self._push(handle, name, img, frame.t_ns, rig.clock)
                self._flush()
            else:
                for name in ("shear_x", "shear_y", "normal_z"):
                    self._mark_unchanged(name, frame.t_ns)
        with self._lock:
            controller = self._controller if self._controller_rig is rig else None
        target_force = 0.0
        if controller is not None and self._hand.value:
            try:
                status = controller.step(fz, t_ns=frame.t_ns)
            except FarmError as err:  # the gripper went away: hand control ends, the images keep flowing
                self._set_hand_off(f"hand control stopped: {err}")
            else:
                target_force = float(status.target_force_n or 0.0)
        width_mm = self._last_width_mm
        if rig.gripper is not None and rig.gripper.connected:
            with contextlib.suppress(FarmError):
                width_mm = 1000.0 * rig.gripper.read_latest(self.config.max_sample_age_s).width_m
        self._last_width_mm = width_mm
        t_s = time.monotonic() - self._t0
        with self._lock:
            self._plot.append((t_s, target_force, fz, width_mm))
            while self._plot and self._plot[0][0] < t_s - self.config.plot_window_s:
                self._plot.popleft()

    # -- plot, status, scene ------------------------------------------------------------------------------
    def _update_plot_and_status(self) -> None:
        with self._lock:
            rows = list(self._plot)
            controller = self._controller
        if rows:
            arr = np.asarray(rows, dtype=np.float64)
            arr = np.where(np.isfinite(arr), arr, 0.0)
            self._uplot.data = tuple(np.ascontiguousarray(arr[:, i]) for i in range(4))
        snap = self.runtime.snapshot()
        state = getattr(snap, "state", "?")
        message = getattr(snap, "message", None) or ""
        expert = ""
        if getattr(snap, "operator_running", False):
            expert = " · scripted expert demonstrating (in its own task world)"
        self._state_md.content = f"**rig**: {state} {message}{expert}"
        if controller is not None and self._hand.value:
            st = controller.status()
            self._mode_md.content = (
                f"**gripper mode**: {st.mode} (hand control; estimate {st.force_filtered_n:.2f} N, "
                f"target {float(st.target_force_n or 0.0):.1f} N)"
            )
        else:
            self._mode_md.content = "**gripper mode**: - (no controller of this view running)"
        self._force_md.content = f"**force**: {self.force_source.detail}; normal {self._last_fz:.2f} N"

    def _update_scene(self) -> None:
        rig = self.display_rig()
        if rig is None:
            return
        world = rig.extras.get("world") if rig.is_sim else None
        target: npt.NDArray[np.float64] | None = None
        if world is not None:
            if self._scene is None or self._scene_rig is not rig:
                if self._scene is not None:
                    self._scene.remove()
                # built from the (constant) model with data of its own: the simulation keeps running
                self._scene = MujocoScene(self.server, world.model, None, self.config.scene)
                self._scene_rig = rig
            if not world.lock.acquire(timeout=self.config.world_lock_timeout_s):
                self.scene_skips += 1
                return
            try:
                xpos = np.array(world.data.xpos)
                xquat = np.array(world.data.xquat)
                target = np.array(world.ee_target())
            finally:
                world.lock.release()
            self._scene.update(xpos, xquat)
        elif rig.arm is not None and rig.arm.connected:
            with contextlib.suppress(FarmError):
                target = np.asarray(rig.arm.read_latest(self.config.max_sample_age_s).T_base_ee)
        if target is None or not np.all(np.isfinite(target)):
            return
        wxyz, pos = T_to_wxyz_pos(target)
        if not math.isclose(float(np.linalg.norm(wxyz)), 1.0, abs_tol=1e-3):
            return
        self._target_frame.wxyz, self._target_frame.position = wxyz, pos

    def close(self) -> None:
        """Stop the threads and the viser server (a hand-control session ends; the rig holds its targets)."""
        self._stop.set()
        self._wake.set()
        if self._unsubscribe is not None:
            with contextlib.suppress(Exception):
                self._unsubscribe()
        self._feats_backlog.wake_all()
        with self._feats_threads_lock:  # no worker starts after _stop is set, so this list is complete
            workers = list(self._feats_threads)
        for th in [*self._threads, *workers, *([self._loader] if self._loader is not None else [])]:
            th.join(timeout=2.0)
        self.server.stop()
