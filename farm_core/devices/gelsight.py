"""GelSight Mini driver (V4L2 webcam) implementing :class:`~farm_core.devices.interfaces.TactileSensor`.

The sensor is found by name among the V4L2 devices: the links in ``/dev/v4l/by-id`` whose name contains
"GelSight" (e.g. ``usb-GelSight_Inc_GelSight_Mini_R0B_...-video-index0``), else the kernel names in
``/sys/class/video4linux/*/name``. A capture thread reads frames through ``cv2.VideoCapture``, applies
the FEATS crop (raw frame -> 240x320x3 uint8 RGB) and publishes the newest as a
:class:`~farm_core.devices.samples.TactileFrame` at the sensor rate (25 Hz). The same code path reads a
video file or an image sequence (``frames/%03d.png``) given as ``source``, paced to ``rate_hz``.
"""

from __future__ import annotations

import logging
import threading
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from farm_core.clock import Clock
from farm_core.devices.interfaces import TactileSensor
from farm_core.devices.samples import TactileFrame
from farm_core.errors import ConfigurationError, DataError, DeviceError
from farm_core.force.marker_reference import MarkerReference, load_marker_reference
from farm_core.force.preprocess import CROP_WH, feats_crop

log = logging.getLogger(__name__)

BY_ID_DIR = "/dev/v4l/by-id"
SYS_V4L_DIR = "/sys/class/video4linux"


class GelSightSettings(BaseModel):
    """Rig-file settings of a GelSight Mini.

    ``source``: a device path (``/dev/video2``, a ``/dev/v4l/by-id/...`` link), a video file or an image
    sequence pattern; when empty the sensor is found by ``name_contains`` in ``by_id_dir``.
    ``raw``: frames are raw sensor frames and get the FEATS crop (False: they already are 320x240 crops).
    ``loop``: restart a file source at its end. ``capture_width``/``capture_height``: ask the camera for
    this resolution. ``marker_reference``: this sensor's no-contact frame (PNG, written by
    ``farm calibrate tactile-reference``), which the force estimator's marker shear registers the dots to.
    """

    model_config = ConfigDict(extra="forbid")

    source: str | None = None
    name_contains: str = "GelSight"
    by_id_dir: str = BY_ID_DIR
    rate_hz: float = Field(25.0, gt=0, le=200)
    raw: bool = True
    loop: bool = False
    capture_width: int | None = Field(None, gt=0)
    capture_height: int | None = Field(None, gt=0)
    open_timeout_s: float = Field(3.0, gt=0)
    marker_reference: str | None = None


def find_gelsight_device(name_contains: str = "GelSight", by_id_dir: str | Path = BY_ID_DIR) -> str:
    """Path of the first V4L2 capture device whose name contains ``name_contains`` (case-insensitive).

    Looks at the ``by_id_dir`` links first (preferring ``video-index0``, the capture node), then at the
    kernel device names in ``/sys/class/video4linux``. Raises :class:`DeviceError` listing what it saw.
    """
    needle = name_contains.lower()
    seen: list[str] = []
    by_id = Path(by_id_dir)
    if by_id.is_dir():
        entries = sorted(by_id.iterdir())
        seen += [e.name for e in entries]
        hits = [e for e in entries if needle in e.name.lower()]
        hits.sort(key=lambda e: (not e.name.endswith("index0"), e.name))
        if hits:
            return str(hits[0])
    sys_dir = Path(SYS_V4L_DIR)
    if str(by_id_dir) == BY_ID_DIR and sys_dir.is_dir():
        for node in sorted(sys_dir.iterdir()):
            name_file = node / "name"
            try:
                name = name_file.read_text().strip()
            except OSError:
                continue
            seen.append(f"{node.name} ({name})")
            if needle in name.lower() and (node / "index").is_file() and (node / "index").read_text().strip() == "0":
                return f"/dev/{node.name}"
    listed = ", ".join(seen) if seen else "none"
    raise DeviceError(
        f"no V4L2 device named like '{name_contains}' (looked in {by_id_dir} and {SYS_V4L_DIR}; found: {listed}). "
        "Plug the GelSight Mini in (USB), check `v4l2-ctl --list-devices`, or set 'source' in the rig file"
    )


class GelSightMini(TactileSensor):
    """A GelSight Mini (or a recorded video of one) delivering FEATS crops at ``rate_hz``."""

    def __init__(self, name: str, settings: GelSightSettings | None = None, clock: Clock | None = None) -> None:
        super().__init__(name, clock)
        self.settings = settings or GelSightSettings.model_validate({})
        self._cap: cv2.VideoCapture | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._source: str | None = None
        self._is_file = False
        self._seq = 0
        self.error: str | None = None
        self._marker_reference: MarkerReference | None = None
        if self.settings.marker_reference:
            try:
                self._marker_reference = load_marker_reference(self.settings.marker_reference)
            except DataError as err:
                raise ConfigurationError(f"devices.tactile ({name}, gelsight_mini): marker_reference: {err}") from err

    @classmethod
    def from_settings(cls, name: str, settings: dict[str, Any]) -> GelSightMini:
        """Registry factory: validate ``settings`` (unknown fields are an error)."""
        try:
            parsed = GelSightSettings.model_validate(settings)
        except ValidationError as err:
            fields = "; ".join(f"{'.'.join(str(x) for x in e['loc'])}: {e['msg']}" for e in err.errors())
            raise ConfigurationError(f"devices.tactile ({name}, gelsight_mini): {fields}") from err
        return cls(name, parsed)

    @property
    def rate_hz(self) -> float:
        return self.settings.rate_hz

    @property
    def marker_reference(self) -> MarkerReference | None:
        return self._marker_reference

    def set_marker_reference(self, reference: MarkerReference | None) -> None:
        """Use ``reference`` (e.g. just calibrated) from now on; None: the estimator's shipped one."""
        self._marker_reference = reference

    @property
    def source(self) -> str | None:
        """The opened source (device path, file or pattern), once connected."""
        return self._source

    # -- lifecycle -------------------------------------------------------------------------------
    def _resolve_source(self) -> tuple[str, bool]:
        s = self.settings
        if s.source:
            src = s.source
            path = Path(src)
            is_device = src.startswith("/dev/")
            if not is_device and "%" not in src and not path.exists():
                raise DeviceError(
                    f"{self.name}: GelSight source '{src}' does not exist (a device, video file or pattern)"
                )
            return src, not is_device
        return find_gelsight_device(s.name_contains, s.by_id_dir), False

    def _open(self) -> cv2.VideoCapture:
        assert self._source is not None
        if self._is_file:
            cap = cv2.VideoCapture(self._source)
        else:
            cap = cv2.VideoCapture(self._source, cv2.CAP_V4L2)
            if self.settings.capture_width:
                cap.set(cv2.CAP_PROP_FRAME_WIDTH, self.settings.capture_width)
            if self.settings.capture_height:
                cap.set(cv2.CAP_PROP_FRAME_HEIGHT, self.settings.capture_height)
            cap.set(cv2.CAP_PROP_BUFFERSIZE, 1)
        if not cap.isOpened():
            cap.release()
            raise DeviceError(
                f"{self.name}: cannot open GelSight source '{self._source}' with OpenCV: check permissions "
                "(video group), that no other program holds the camera, or the file format"
            )
        return cap

    def _connect(self) -> None:
        self._source, self._is_file = self._resolve_source()
        self._cap = self._open()
        self._stop.clear()
        self.error = None
        first = self._grab()
        if first is None:
            self._cap.release()
            self._cap = None
            raise DeviceError(f"{self.name}: '{self._source}' opened but delivered no frame; replug the sensor")
        self._publish_frame(first)
        self._thread = threading.Thread(target=self._run, name=f"gelsight-{self.name}", daemon=True)
        self._thread.start()

    def _disconnect(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        if self._cap is not None:
            self._cap.release()
            self._cap = None

    # -- capture ---------------------------------------------------------------------------------
    def _grab(self) -> np.ndarray | None:
        """Read one BGR frame (rewinding a file source when ``loop``); None at the end or on failure."""
        assert self._cap is not None
        deadline = time.monotonic() + self.settings.open_timeout_s
        while not self._stop.is_set():
            ok, frame = self._cap.read()
            if ok and frame is not None:
                return np.asarray(frame)
            if self._is_file:
                if not self.settings.loop:
                    return None
                self._cap.release()
                self._cap = self._open()
                continue
            if time.monotonic() > deadline:
                return None
            time.sleep(0.005)
        return None

    def _to_crop(self, bgr: np.ndarray) -> np.ndarray:
        if self.settings.raw:
            return feats_crop(bgr, bgr=True)
        if bgr.shape[:2] != (CROP_WH[1], CROP_WH[0]):
            raise DeviceError(
                f"{self.name}: frame is {bgr.shape[1]}x{bgr.shape[0]} but raw=False expects 320x240 FEATS crops; "
                "set raw = true for a live sensor"
            )
        return np.ascontiguousarray(bgr[..., ::-1])

    def _publish_frame(self, bgr: np.ndarray) -> None:
        t_ns = self.clock.now_ns()
        self._publish(TactileFrame(t_ns=t_ns, image=self._to_crop(bgr), seq=self._seq))
        self._seq += 1

    def _run(self) -> None:
        period = 1.0 / self.settings.rate_hz
        next_t = time.monotonic() + period
        while not self._stop.is_set():
            frame = self._grab()
            if frame is None:
                if not self._stop.is_set():
                    self.error = f"GelSight source '{self._source}' stopped delivering frames"
                    log.warning("%s: %s", self.name, self.error)
                return
            now = time.monotonic()
            # pace to the sensor rate (a live camera blocks in read() anyway)
            if next_t > now and self._stop.wait(next_t - now):
                return
            next_t = max(next_t + period, time.monotonic())
            try:
                self._publish_frame(frame)
            except DeviceError as err:
                self.error = str(err)
                log.error("%s: %s", self.name, err)
                return
