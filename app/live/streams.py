"""The live view's image streams: the wrist camera, the tactile image and the three force channels, each a
viser GUI image, with what was sent on each (:class:`ImageSendStats`) for ``farm bench stream``.

An image equal to the last one sent is not encoded again; it is sent again (its encoding reused) only with
``resend_unchanged``. With ``flush_images`` a sample's images go to the browsers at once.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import cv2
import numpy as np
import numpy.typing as npt
import viser

from app.live.colormap import colorize_grid
from app.live.config import LiveViewConfig
from farm_core.clock import Clock
from farm_core.devices.samples import TactileFrame
from farm_core.errors import FarmError
from farm_core.rig import Rig

#: the image streams the view sends, in order
IMAGE_STREAMS = ("wrist", "tactile", "shear_x", "shear_y", "normal_z")
#: the force channels of :data:`IMAGE_STREAMS`
FORCE_STREAMS = ("shear_x", "shear_y", "normal_z")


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
class ImageSendStats:
    """Per image stream: updates sent, and the recent ones (:class:`SentImage`); ``unchanged``: the new
    samples whose image equalled the one last sent, so the browser already showed it and nothing was sent,
    as (when that was found, host monotonic ns; the sample's capture on the device clock, ns)."""

    sent: int = 0
    sends: deque[SentImage] = field(default_factory=lambda: deque(maxlen=4096))
    unchanged: deque[tuple[int, int]] = field(default_factory=lambda: deque(maxlen=4096))


class ImageStreams:
    """The GUI images of :data:`IMAGE_STREAMS` (built in the server's GUI when made) and their sending."""

    def __init__(self, server: viser.ViserServer, config: LiveViewConfig) -> None:
        self.server = server
        self.config = config
        self.stats: dict[str, ImageSendStats] = {k: ImageSendStats() for k in IMAGE_STREAMS}
        self._lock = threading.Lock()
        self._last_pushed: dict[str, npt.NDArray[Any]] = {}
        self._last_grid: npt.NDArray[np.float64] | None = None
        gui = server.gui
        with gui.add_folder("Wrist camera"):
            wrist = gui.add_image(
                np.zeros((48, 64, 3), np.uint8), format="jpeg", jpeg_quality=config.wrist_jpeg_quality
            )
        with gui.add_folder("Tactile"):
            tactile = gui.add_image(
                np.zeros((48, 64, 3), np.uint8), format="jpeg", jpeg_quality=config.tactile_jpeg_quality
            )
        r = config.force_ranges
        with gui.add_folder("Force distribution (shear x, shear y, normal z)"):
            blank = np.zeros((24 * r.upscale, 32 * r.upscale, 3), np.uint8)
            fx = gui.add_image(blank, label=f"shear x (±{r.shear_abs_n:g} N/cell)", format="png")
            fy = gui.add_image(blank, label=f"shear y (±{r.shear_abs_n:g} N/cell)", format="png")
            fz = gui.add_image(blank, label=f"normal z ({r.normal_min_n:g}..0 N/cell)", format="png")
        #: the GUI image of each stream (their uuids identify the streams on the wire)
        self.handles: dict[str, viser.GuiImageHandle] = {
            "wrist": wrist,
            "tactile": tactile,
            "shear_x": fx,
            "shear_y": fy,
            "normal_z": fz,
        }

    def push(self, stream: str, img: npt.NDArray[Any], capture_ns: int, clock: Clock) -> bool:
        """Send ``img``, captured at ``capture_ns`` on ``clock`` (the rig's), on ``stream``; with
        ``resend_unchanged`` off, not when it equals the last one sent."""
        handle = self.handles[stream]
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
                self.mark_unchanged(stream, capture_ns)
                return False
            handle._queue_update("_data", handle._data)  # the same bytes again, as a video stream repeats a frame
        st = self.stats[stream]
        key = hash(handle._data)
        with self._lock:
            st.sent += 1
            st.sends.append(SentImage(queued_ns, queued_ns - max(0, now_ns - capture_ns), capture_ns, key))
        return True

    def recent(self, stream: str) -> tuple[list[SentImage], list[tuple[int, int]]]:
        """Copies of ``stream``'s recent sends and unchanged samples (see :class:`ImageSendStats`), taken
        together while the view streams on."""
        st = self.stats[stream]
        with self._lock:
            return list(st.sends), list(st.unchanged)

    def flush(self) -> None:
        """Send what is queued now (see ``LiveViewConfig.flush_images``)."""
        if self.config.flush_images:
            self.server.flush()

    def mark_unchanged(self, stream: str, capture_ns: int) -> None:
        with self._lock:
            self.stats[stream].unchanged.append((time.monotonic_ns(), capture_ns))

    def show_wrist(self, rig: Rig | None, wait_s: float, stop: threading.Event) -> None:
        """Send ``rig``'s next wrist-camera frame, waiting up to ``wait_s`` for it (the display width at most);
        without a camera, wait ``wait_s`` (or until ``stop``)."""
        cam_dev = rig.camera if rig is not None else None
        if rig is None or cam_dev is None or not cam_dev.connected:
            stop.wait(wait_s)
            return
        try:
            cam = cam_dev.read(timeout_s=max(wait_s, 0.001))
        except FarmError:
            return  # no new frame in time (read waited already)
        img: npt.NDArray[Any] = cam.image
        w = self.config.wrist_display_width_px
        if img.shape[1] > w:
            img = cv2.resize(img, (w, round(img.shape[0] * w / img.shape[1])), interpolation=cv2.INTER_AREA)
        if self.push("wrist", img, cam.t_ns, rig.clock):
            self.flush()

    def show_tactile(self, frame: TactileFrame, clock: Clock) -> None:
        """Send the tactile image of ``frame`` (while a browser is connected)."""
        image = frame.image if self.server.get_clients() else None
        if image is not None and self.push("tactile", image, frame.t_ns, clock):
            self.flush()

    def show_force(self, grid: npt.NDArray[np.float64], capture_ns: int, clock: Clock) -> None:
        """Send the three colour-mapped channels of a force grid (3x24x32, N per cell) while a browser is
        connected; with ``resend_unchanged`` off, a grid equal to the last one counts as unchanged."""
        if not self.server.get_clients():
            return
        last = self._last_grid
        if self.config.resend_unchanged or last is None or not np.array_equal(last, grid):
            self._last_grid = grid
            for name, img in zip(FORCE_STREAMS, colorize_grid(grid, self.config.force_ranges), strict=True):
                self.push(name, img, capture_ns, clock)
            self.flush()
        else:
            for name in FORCE_STREAMS:
                self.mark_unchanged(name, capture_ns)
