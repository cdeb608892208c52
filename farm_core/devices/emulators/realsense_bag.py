"""Write a RealSense recording through librealsense's own software device and recorder.

librealsense 2.56+ records ROS 2 bags (``.db3``); the driver plays such a file back with
``rs.config.enable_device_from_file`` exactly as it would a recording of a real D405. The frames written
here encode their index so a test can check order and content: pixel (0, 0) holds ``index % 256`` in red,
``index // 256`` in green, and the rest of the image is a fixed gradient.
"""

from __future__ import annotations

import time
from pathlib import Path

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
    profile = sensor.add_video_stream(vs)
    recorder = rs.recorder(str(out), dev)
    queue = rs.frame_queue(n_frames + 1)
    sensor.open(profile)
    sensor.start(queue)
    try:
        for i in range(n_frames):
            frame = rs.software_video_frame()
            frame.pixels = synthetic_frame(i, width, height)
            frame.bpp = 3
            frame.stride = width * 3
            frame.timestamp = i * 1000.0 / fps
            frame.domain = rs.timestamp_domain.hardware_clock
            frame.frame_number = i
            frame.profile = profile.as_video_stream_profile()
            sensor.on_video_frame(frame)
            time.sleep(1.0 / fps)  # the recorder stamps frames as they arrive
    finally:
        sensor.stop()
        sensor.close()
        del recorder  # the recorder flushes and closes the file when released
    return out
