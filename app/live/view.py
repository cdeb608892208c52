"""The viser live view: the rig in 3D, wrist and tactile images, force channels, a force/width plot, the
controller mode, and hand controls (transform gizmo, nudge buttons, width and force) for recording in
simulation.

It runs its own viser server (its own port, loopback by default) and is made of parts with one job each:
the 3D scene (:class:`app.live.scene_view.SceneView`), the image streams
(:class:`app.live.streams.ImageStreams`), the force estimate (:class:`app.live.force_worker.ForceWorker`),
hand control (:class:`app.live.hand_control.HandControl`) and the status and plot panels
(:mod:`app.live.panels`). This class runs two threads that feed them:

* ``live-images`` sends each new wrist-camera frame (downscaled to ``wrist_display_width_px``), the 3D
  scene (at ``scene_rate_hz``) and the plot and status text (at ``plot_rate_hz``);
* ``live-force`` sends each new tactile frame and hands it to the force worker, whose estimates come back
  (in capture order) as three colour-mapped channel images and, under hand control, step the dual-mode
  gripper controller.

With ``thread_nice`` > 0 the view's threads run that many nice steps below the thread that made the view, so
that on busy cores the simulation (and a recorder) come first. The image threads wait on the camera and the
tactile sensor for their next frame (``Device.read``: always the newest frame, never a backlog); everything
else is read with ``read_latest``, and the scene's poses are waited for at most ``world_lock_timeout_s``.
While no browser is connected the threads only look for one every ``idle_poll_s``.
"""

from __future__ import annotations

import contextlib
import logging
import threading
import time
from typing import Any

import numpy as np
import numpy.typing as npt
import viser

from app.live.config import LiveViewConfig
from app.live.force_worker import ForceResult, ForceSource, ForceWorker
from app.live.hand_control import HandControl
from app.live.panels import ForcePlot, StatusPanel
from app.live.runtime_view import RuntimeView
from app.live.scene_view import SceneView
from app.live.streams import ImageSendStats, ImageStreams
from app.live.threads import lower_priority
from farm_core.devices.samples import TactileFrame
from farm_core.errors import FarmError
from farm_core.rig import Rig

log = logging.getLogger(__name__)


class LiveView:
    """One viser server showing one lab runtime; ``close()`` stops it.

    ``force_pipeline`` overrides the FEATS pipeline (see :class:`app.live.force_worker.ForceWorker`).
    """

    def __init__(self, runtime: RuntimeView, config: LiveViewConfig | None = None, force_pipeline: Any = None) -> None:
        self.runtime = runtime
        self.config = config or LiveViewConfig()
        self.server = viser.ViserServer(host=self.config.host, port=self.config.port, label="FARM Lab", verbose=False)
        self._stop = threading.Event()
        self._wake = threading.Event()  # a client connected, or the runtime changed
        self._last_width_mm = 0.0
        self._last_fz = 0.0
        self.force = ForceWorker(self.config, self._apply_force, force_pipeline)
        self.scene = SceneView(self.server, self.config)
        gui = self.server.gui
        self.status = StatusPanel(gui, self.force.source.detail)
        self.streams = ImageStreams(self.server, self.config)
        self.plot = ForcePlot(gui, self.config)
        self.hand = HandControl(self.server, runtime, self.config, self._wake)
        self.server.on_client_connect(lambda _c: self._wake.set())
        self.server.on_client_disconnect(lambda _c: self.hand.on_client_gone())
        unsubscribe = getattr(runtime, "subscribe", None)
        self._unsubscribe = unsubscribe(self._on_runtime_event) if callable(unsubscribe) else None
        self._threads = [
            threading.Thread(target=self._image_loop, name="live-images", daemon=True),
            threading.Thread(target=self._force_loop, name="live-force", daemon=True),
        ]
        for th in self._threads:
            th.start()

    # -- what callers read --------------------------------------------------------------------------
    @property
    def port(self) -> int:
        return int(self.server.get_port())

    @property
    def url(self) -> str:
        host = self.config.host if self.config.host not in ("0.0.0.0", "::") else "127.0.0.1"
        return f"http://{host}:{self.port}/"

    def n_clients(self) -> int:
        return len(self.server.get_clients())

    @property
    def stats(self) -> dict[str, ImageSendStats]:
        """What was sent on each image stream (see :class:`app.live.streams.ImageSendStats`)."""
        return self.streams.stats

    def image_handles(self) -> dict[str, viser.GuiImageHandle]:
        """The GUI image of each of :data:`app.live.streams.IMAGE_STREAMS` (their uuids identify the streams
        on the wire)."""
        return dict(self.streams.handles)

    def control_ids(self) -> dict[str, str]:
        """Wire ids of the hand controls (see :meth:`app.live.hand_control.HandControl.control_ids`)."""
        return self.hand.control_ids()

    @property
    def hand_control(self) -> bool:
        """Whether hand control is on (see :attr:`app.live.hand_control.HandControl.active`)."""
        return self.hand.active

    @property
    def force_source(self) -> ForceSource:
        """Where the force shown comes from."""
        return self.force.source

    @property
    def feats_pipeline(self) -> Any:
        """The loaded FEATS pipeline (None while it loads or without FEATS)."""
        return self.force.pipeline

    @property
    def feats_skipped(self) -> int:
        """Tactile frames FEATS had no time for (see :attr:`app.live.force_worker.ForceWorker.skipped`)."""
        return self.force.skipped

    @property
    def scene_skips(self) -> int:
        """Scene updates skipped because the poses could not be read in time."""
        return self.scene.skips

    def force_of(self, frame: TactileFrame, rig: Rig | None = None) -> ForceResult:
        """The force of one tactile frame of ``rig`` (see :meth:`app.live.force_worker.ForceWorker.force_of`)."""
        return self.force.force_of(frame, rig)

    def display_rig(self) -> Rig | None:
        """The rig shown: the current activity's own rig where the runtime names one, else the runtime's."""
        active = getattr(self.runtime, "active_rig", None)
        if callable(active):
            with contextlib.suppress(Exception):
                rig = active()
                if rig is not None:
                    return rig
        return self.runtime.rig

    # -- the threads --------------------------------------------------------------------------------
    def _idle(self) -> bool:
        """True (after waiting ``idle_poll_s``) when no browser is connected and hand control is off."""
        self._wake.clear()  # before looking: a client that connects from here on wakes the wait below
        if self.server.get_clients() or self.hand.switched_on:
            return False
        self._wake.wait(self.config.idle_poll_s)
        return True

    def _image_loop(self) -> None:
        lower_priority(self.config.thread_nice)
        cfg = self.config
        next_scene = next_plot = 0.0
        while not self._stop.is_set():
            if self._idle():
                next_scene = next_plot = 0.0  # a new client gets everything at once
                continue
            try:
                # wait for the next camera frame, but not past the next scene or plot update
                wait_s = min(max(min(next_scene, next_plot) - time.monotonic(), 0.0), 1.0 / cfg.scene_rate_hz)
                self.streams.show_wrist(self.display_rig(), wait_s, self._stop)
                now = time.monotonic()
                if now >= next_scene:
                    self.scene.update(self.display_rig())
                    next_scene = now + 1.0 / cfg.scene_rate_hz
                if now >= next_plot:
                    self._update_plot_and_status()
                    next_plot = now + 1.0 / cfg.plot_rate_hz
            except Exception:
                log.exception("live view update failed")
                self._stop.wait(1.0)

    def _force_loop(self) -> None:
        lower_priority(self.config.thread_nice)
        while not self._stop.is_set():
            if self._idle():
                continue
            rig = self.display_rig()
            tac = rig.tactile if rig is not None else None
            if rig is None or tac is None or not tac.connected:
                self._stop.wait(self.config.idle_poll_s)
                continue
            try:
                frame = tac.read(timeout_s=0.5)
            except FarmError:
                continue  # not streaming (yet); read() waited already
            try:
                # the tactile image at once; the force from the ground truth inline or from FEATS on the
                # force worker's threads (a slow estimator never holds up the tactile image)
                self.streams.show_tactile(frame, rig.clock)
                self.force.estimate(rig, frame)
            except Exception:
                log.exception("live view force update failed")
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
                self.force.source = ForceSource("none", "no force: the frame has neither an image nor ground truth")
            return
        self._last_fz = fz
        self.streams.show_force(grid, frame.t_ns, rig.clock)
        target_force = self.hand.step(rig, fz, frame.t_ns)
        width_mm = self._last_width_mm
        if rig.gripper is not None and rig.gripper.connected:
            with contextlib.suppress(FarmError):
                width_mm = 1000.0 * rig.gripper.read_latest(self.config.max_sample_age_s).width_m
        self._last_width_mm = width_mm
        self.plot.append(target_force, fz, width_mm)

    def _update_plot_and_status(self) -> None:
        self.plot.refresh()
        force_text = f"**force**: {self.force.source.detail}; normal {self._last_fz:.2f} N"
        self.status.update(self.runtime.snapshot(), self.hand.mode_text(), force_text)

    def _on_runtime_event(self, event: Any) -> None:
        self.hand.on_runtime_event(getattr(event, "kind", ""))
        self._wake.set()

    def close(self) -> None:
        """Stop the threads and the viser server (a hand-control session ends; the rig holds its targets)."""
        self._stop.set()
        self._wake.set()
        if self._unsubscribe is not None:
            with contextlib.suppress(Exception):
                self._unsubscribe()
        self.force.stop()
        for th in self._threads:
            th.join(timeout=2.0)
        self.force.join(timeout_s=2.0)
        self.server.stop()
