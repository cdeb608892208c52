"""Write a RealSense recording through librealsense's own software device and recorder.

librealsense 2.56+ records ROS 2 bags (``.db3``); the driver plays such a file back with
``rs.config.enable_device_from_file`` exactly as it would a recording of a real D405.
:func:`write_frames` records given frames (a recorded episode's wrist images, for the emulated rig). The
synthetic frames of :func:`write_recording` encode their index so a test can check order and content:
pixel (0, 0) holds ``index % 256`` in red, ``index // 256`` in green, and the rest of the image is a fixed
gradient.
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

D405_NAME = "Intel RealSense D405"


def synthetic_frame(index: int, width: int, height: int) -> npt.NDArray[np.uint8]:
    """The HxWx3 uint8 RGB image of frame ``index`` (see the module docstring)."""
    img = np.empty((height, width, 3), dtype=np.uint8)
    img[..., 0] = (np.arange(width, dtype=np.int64)[None, :] * 255 // max(width - 1, 1)).astype(np.uint8)
    img[..., 1] = (np.arange(height, dtype=np.int64)[:, None] * 255 // max(height - 1, 1)).astype(np.uint8)
    img[..., 2] = (index * 7) % 256
    img[0, 0] = (index % 256, (index // 256) % 256, 0)
    return img


def write_recording(
    path: str | Path,
    n_frames: int = 15,
    *,
    serial: str = "000000000405",
    width: int = 848,
    height: int = 480,
    fps: int = 30,
) -> Path:
    """Record ``n_frames`` RGB8 colour frames from a software device that identifies as a D405 with ``serial``.

    ``path`` must end in ``.db3`` (librealsense's recording format). Returns the path.
    """
    frames = (synthetic_frame(i, width, height) for i in range(n_frames))
    return write_frames(path, frames, serial=serial, width=width, height=height, fps=fps)


def write_frames(
    path: str | Path,
    frames: Iterable[npt.NDArray[np.uint8]],
    *,
    serial: str = "000000000405",
    width: int = 848,
    height: int = 480,
    fps: int = 30,
) -> Path:
    """Record ``frames`` (each HxWx3 uint8 RGB, ``height`` x ``width``) as the colour stream of a software
    device that identifies as a D405 with ``serial``, frame i at ``i / fps`` s (wall time: the recorder
    stamps frames as they arrive, so writing takes as long as the frames last, and ``frames`` must yield
    each in well under a period).

    ``path`` must end in ``.db3`` (librealsense's recording format). Returns the path.
    """
    import pyrealsense2 as rs

    out = Path(path)
    if out.suffix != ".db3":
        raise ValueError(f"librealsense records .db3 files, got '{out.name}'")
    out.parent.mkdir(parents=True, exist_ok=True)
    dev = rs.software_device()
    dev.register_info(rs.camera_info.name, D405_NAME)
    dev.register_info(rs.camera_info.serial_number, serial)
    dev.register_info(rs.camera_info.product_id, "0B5B")
    sensor = dev.add_sensor("Stereo Module")
    profile = sensor.add_video_stream(_colour_stream(rs, width, height, fps))
    recorder = rs.recorder(str(out), dev)
    queue = rs.frame_queue(2)
    sensor.open(profile)
    sensor.start(queue)
    t0 = time.monotonic()
    i = -1
    try:
        for i, pixels in enumerate(frames):
            # the recorder stamps frames as they arrive: hand each over at its own time, not a period after
            # the last one (which would add the time spent making each frame)
            time.sleep(max(0.0, t0 + i / fps - time.monotonic()))
            if pixels.shape != (height, width, 3) or pixels.dtype != np.uint8:
                raise ValueError(f"frame {i} is {pixels.shape} {pixels.dtype}, expected ({height}, {width}, 3) uint8")
            frame = rs.software_video_frame()
            frame.pixels = np.ascontiguousarray(pixels)
            frame.bpp = 3
            frame.stride = width * 3
            frame.timestamp = i * 1000.0 / fps
            frame.domain = rs.timestamp_domain.hardware_clock
            frame.frame_number = i
            frame.profile = profile.as_video_stream_profile()
            sensor.on_video_frame(frame)
            with contextlib.suppress(RuntimeError):
                queue.poll_for_frame()  # keep the queue from filling: only the recorder needs the frames
        time.sleep(max(0.0, t0 + (i + 1) / fps - time.monotonic()))  # the last frame lasts a period too
    finally:
        sensor.stop()
        sensor.close()
        del recorder  # the recorder flushes and closes the file when released
    return out


def _colour_stream(rs: Any, width: int, height: int, fps: int) -> Any:
    """The RGB8 colour stream description of a D405-like software sensor (pinhole, no distortion)."""
    intr = rs.intrinsics()
    intr.width, intr.height = width, height
    intr.fx = intr.fy = 0.5 * width
    intr.ppx, intr.ppy = width / 2.0, height / 2.0
    intr.model = rs.distortion.none
    intr.coeffs = [0.0] * 5
    vs = rs.video_stream()
    vs.type, vs.index, vs.uid = rs.stream.color, 0, 0
    vs.width, vs.height, vs.fps, vs.bpp = width, height, fps, 3
    vs.fmt = rs.format.rgb8
    vs.intrinsics = intr
    return vs
