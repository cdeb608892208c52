"""The RealSense driver through pyrealsense2, on a recording written by librealsense's software device."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest

from farm_core.devices.emulators.realsense_bag import synthetic_frame, write_recording
from farm_core.devices.realsense import RealSenseCamera, list_serials
from farm_core.devices.samples import CameraFrame
from farm_core.errors import ConfigurationError, DeviceError

SERIAL = "218622270405"


@pytest.fixture(scope="module")
def recording(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_recording(tmp_path_factory.mktemp("rs") / "d405.db3", n_frames=12, serial=SERIAL)


def test_playback_delivers_the_recorded_frames_in_order(recording: Path) -> None:
    settings = {"serial": SERIAL, "playback_file": str(recording), "repeat_playback": False}
    cam = RealSenseCamera.from_settings("lab.camera", settings)
    assert cam.resolution == (848, 480) and cam.rate_hz == 30.0
    frames: list[CameraFrame] = []
    with cam:
        assert cam.device_serial == SERIAL and "D405" in (cam.device_name or "")
        t0 = time.monotonic()
        while len(frames) < 12 and time.monotonic() - t0 < 5.0:
            try:
                frames.append(cam.read(timeout_s=0.5))
            except DeviceError:
                break
    assert len(frames) >= 10
    indices = [int(f.image[0, 0, 0]) + 256 * int(f.image[0, 0, 1]) for f in frames]
    assert indices == sorted(indices) and len(set(indices)) == len(indices)
    for f, i in zip(frames, indices, strict=True):
        assert f.image.shape == (480, 848, 3) and f.image.dtype == np.uint8
        assert np.array_equal(f.image, synthetic_frame(i, 848, 480))
        assert f.seq == i
    # real-time playback at about 30 Hz, not a burst (the recorder stamps arrival times, which a loaded
    # machine stretches, so only a lower bound is tight)
    span_s = (frames[-1].t_ns - frames[0].t_ns) / 1e9
    nominal_s = (indices[-1] - indices[0]) / 30.0
    assert 0.6 * nominal_s < span_s < 3.0 * nominal_s


def test_recording_of_another_camera_is_refused(recording: Path) -> None:
    cam = RealSenseCamera.from_settings("c", {"serial": "999", "playback_file": str(recording)})
    with pytest.raises(ConfigurationError, match=f"serial {SERIAL}, not 999"):
        cam.connect()
    assert not cam.connected


def test_missing_camera_names_the_serial_and_what_to_check() -> None:
    assert "000000000001" not in list_serials()
    cam = RealSenseCamera.from_settings("c", {"serial": "000000000001"})
    with pytest.raises(DeviceError, match=r"no RealSense with serial 000000000001.*USB 3.*libusb"):
        cam.connect()


def test_settings_are_validated(tmp_path: Path) -> None:
    with pytest.raises(ConfigurationError, match="serial"):
        RealSenseCamera.from_settings("c", {})
    with pytest.raises(ConfigurationError, match="exposure"):
        RealSenseCamera.from_settings("c", {"serial": "1", "exposure": 3})
    with pytest.raises(ConfigurationError, match="does not exist"):
        RealSenseCamera.from_settings("c", {"playback_file": str(tmp_path / "none.db3")}).connect()


def test_a_camera_that_stops_delivering_is_a_fault(recording: Path) -> None:
    settings = {
        "playback_file": str(recording),
        "repeat_playback": True,
        "frame_timeout_s": 0.1,
        "max_missed_frames": 2,
    }
    with RealSenseCamera.from_settings("c", settings) as cam:
        cam.read(timeout_s=1.0)
        cam._pipeline.get_active_profile().get_device().as_playback().pause()  # the "cable" stops delivering
        deadline = time.monotonic() + 3.0
        while cam.fault is None and time.monotonic() < deadline:
            time.sleep(0.05)
        assert cam.fault is not None
        with pytest.raises(DeviceError, match=r"no frame for 2 x 0\.10 s.*USB"):
            for _ in range(10):
                cam.read(timeout_s=0.5)
