"""The wrist RealSense D405 through pyrealsense2: RGB 848x480 at 30 Hz, selected by serial number.

A capture thread waits for colour frames and publishes :class:`CameraFrame` (HxWx3 uint8 RGB, ``t_ns`` host
monotonic time at arrival, ``seq`` the camera's frame number). ``playback_file`` replays a librealsense
recording (``.db3``) through the same pipeline instead of a live camera, which is how the driver is tested.
librealsense needs Debian's ``libusb-1.0-0`` for live cameras.
"""

from __future__ import annotations

import contextlib
import logging
import threading
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from farm_core.clock import Clock
from farm_core.devices.interfaces import Camera
from farm_core.devices.samples import CameraFrame
from farm_core.errors import CommunicationError, ConfigurationError, DeviceError

log = logging.getLogger(__name__)


class RealSenseSettings(BaseModel):
    """``[devices.camera]`` settings of the ``realsense`` driver.

    ``serial``: the camera's serial number (``rs-enumerate-devices -s``); required for a live camera, and
    when given with ``playback_file`` it must match the recording. ``max_missed_frames``: consecutive
    frame timeouts after which the camera is declared failed.
    """

    model_config = ConfigDict(extra="forbid")

    serial: str | None = None
    width: int = Field(default=848, gt=0)
    height: int = Field(default=480, gt=0)
    fps: int = Field(default=30, gt=0)
    playback_file: str | None = None
    repeat_playback: bool = True
    frame_timeout_s: float = Field(default=1.0, gt=0.0)
    max_missed_frames: int = Field(default=3, ge=1)


def list_serials() -> list[str]:
    """Serial numbers of the RealSense cameras attached now (empty without librealsense's USB backend)."""
    import pyrealsense2 as rs

    out = []
    for dev in rs.context().query_devices():
        with contextlib.suppress(RuntimeError):
            out.append(str(dev.get_info(rs.camera_info.serial_number)))
    return out


class RealSenseCamera(Camera):
    """One RealSense camera's colour stream."""

    def __init__(self, name: str, settings: RealSenseSettings | None = None, clock: Clock | None = None) -> None:
        super().__init__(name, clock)
        self.settings = settings or RealSenseSettings()
        self._pipeline: Any = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._fault: DeviceError | None = None
        self.device_name: str | None = None
        self.device_serial: str | None = None
        self.playback_finished = False

    @classmethod
    def from_settings(cls, name: str, settings: dict[str, Any]) -> RealSenseCamera:
        """Build from a rig file's ``[devices.camera]`` table (validated; unknown fields are errors)."""
        try:
            cfg = RealSenseSettings.model_validate(settings)
        except ValidationError as err:
            from farm_core.rig.config import format_validation_error

            raise ConfigurationError(format_validation_error(f"devices.camera ({name}): ", err)) from err
        if cfg.serial is None and cfg.playback_file is None:
            raise ConfigurationError(f"devices.camera ({name}): give serial (live camera) or playback_file")
        return cls(name, cfg)

    @property
    def resolution(self) -> tuple[int, int]:
        return (self.settings.width, self.settings.height)

    @property
    def rate_hz(self) -> float:
        return float(self.settings.fps)

    @property
    def fault(self) -> DeviceError | None:
        """The error that stopped the capture thread, or None."""
        return self._fault

    def _where(self) -> str:
        s = self.settings
        what = f"playback of {s.playback_file}" if s.playback_file else f"serial {s.serial}"
        return f"camera '{self.name}' (RealSense, {what})"

    def intrinsics(self) -> tuple[float, float, float, float, tuple[float, ...]]:
        """Colour intrinsics of the running stream: (fx, fy, cx, cy) in pixels and the distortion coefficients."""
        import pyrealsense2 as rs

        self.require_connected()
        stream = self._pipeline.get_active_profile().get_stream(rs.stream.color).as_video_stream_profile()
        i = stream.get_intrinsics()
        return (float(i.fx), float(i.fy), float(i.ppx), float(i.ppy), tuple(float(c) for c in i.coeffs))

    def _connect(self) -> None:
        import pyrealsense2 as rs

        s = self.settings
        self._fault = None
        self.playback_finished = False
        config = rs.config()
        if s.playback_file is not None:
            path = Path(s.playback_file)
            if not path.is_file():
                raise ConfigurationError(f"{self._where()}: recording '{path}' does not exist")
            config.enable_device_from_file(str(path), repeat_playback=s.repeat_playback)
        else:
            serials = list_serials()
            if s.serial not in serials:
                found = ", ".join(serials) or "none"
                raise DeviceError(
                    f"{self._where()}: no RealSense with serial {s.serial} is attached (found: {found}): plug the "
                    "D405 into a USB 3 port, check 'rs-enumerate-devices -s', install the udev rules "
                    "(99-realsense-libusb.rules) and Debian's libusb-1.0-0, or fix devices.camera.serial"
                )
            config.enable_device(s.serial)
        config.enable_stream(rs.stream.color, s.width, s.height, rs.format.rgb8, s.fps)
        pipeline = rs.pipeline()
        try:
            profile = pipeline.start(config)
        except RuntimeError as err:
            raise DeviceError(
                f"{self._where()}: cannot start colour {s.width}x{s.height} RGB8 at {s.fps} Hz ({err}): check that "
                "the camera supports this mode and no other program uses it"
            ) from err
        dev = profile.get_device()
        self.device_name = str(dev.get_info(rs.camera_info.name))
        self.device_serial = str(dev.get_info(rs.camera_info.serial_number))
        if s.serial is not None and self.device_serial != s.serial:
            pipeline.stop()
            raise ConfigurationError(
                f"{self._where()}: the recording is of serial {self.device_serial}, not {s.serial}: fix "
                "devices.camera.serial or the playback file"
            )
        if s.playback_file is not None:
            dev.as_playback().set_real_time(True)
        self._pipeline = pipeline
        self._stop.clear()
        self._thread = threading.Thread(target=self._capture, name=f"realsense-{self.name}", daemon=True)
        self._thread.start()

    def _capture(self) -> None:
        s = self.settings
        timeout_ms = int(s.frame_timeout_s * 1000)
        missed = 0
        while not self._stop.is_set():
            try:
                frames = self._pipeline.wait_for_frames(timeout_ms)
            except RuntimeError as err:
                if self._stop.is_set():
                    return
                if s.playback_file is not None and not s.repeat_playback:
                    self.playback_finished = True
                    return
                missed += 1
                if missed >= s.max_missed_frames:
                    self._fault = CommunicationError(
                        f"{self._where()}: no frame for {missed} x {s.frame_timeout_s:.2f} s ({err}): check the USB "
                        "cable (USB 3), power, and that the camera was not unplugged; then reconnect"
                    )
                    log.error("%s", self._fault)
                    return
                continue
            missed = 0
            color = frames.get_color_frame()
            if not color:
                continue
            image = np.asanyarray(color.get_data()).copy()
            if image.shape != (s.height, s.width, 3):
                self._fault = DeviceError(f"{self._where()}: frame of shape {image.shape}, expected RGB8")
                return
            self._publish(CameraFrame(t_ns=self.clock.now_ns(), image=image, seq=int(color.get_frame_number())))

    def _disconnect(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=3.0)
            self._thread = None
        pipeline, self._pipeline = self._pipeline, None
        if pipeline is not None:
            with contextlib.suppress(RuntimeError):
                pipeline.stop()

    def read(self, timeout_s: float = 1.0) -> CameraFrame:
        """Block for the next frame; raises the capture fault when the camera failed."""
        self.require_connected()
        if self._fault is not None:
            raise self._fault
        try:
            return super().read(timeout_s)
        except DeviceError:
            if self._fault is not None:
                raise self._fault from None
            raise
