"""GelSight Mini driver through the real cv2.VideoCapture path on video files and image sequences."""

from __future__ import annotations

import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from farm_core.devices.gelsight import GelSightMini, GelSightSettings, find_gelsight_device
from farm_core.errors import ConfigurationError, DeviceError
from farm_core.force.preprocess import feats_crop
from farm_core.rig.registry import driver_factory


def _fixture_frames(gelsight_fixtures: Path) -> list[np.ndarray]:
    """BGR frames: the no-contact frame and the cuboid press, alternating, each with a frame number."""
    a = cv2.imread(str(gelsight_fixtures / "nocontact_rgb.png"))
    b = cv2.imread(str(gelsight_fixtures / "cuboid_10-2-284.png"))
    return [(a if i % 2 == 0 else b).copy() for i in range(12)]


def _write_video(path: Path, frames: list[np.ndarray], size: tuple[int, int] | None = None) -> Path:
    h, w = frames[0].shape[:2] if size is None else (size[1], size[0])
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 25.0, (w, h))
    assert writer.isOpened()
    for f in frames:
        writer.write(f if size is None else cv2.resize(f, (w, h)))
    writer.release()
    return path


def test_video_file_delivers_crops_at_25_hz(tmp_path: Path, gelsight_fixtures: Path) -> None:
    video = _write_video(tmp_path / "gs.avi", _fixture_frames(gelsight_fixtures))
    sensor = GelSightMini("tactile", GelSightSettings(source=str(video), raw=False, loop=True))
    with sensor:
        frames = [sensor.read(timeout_s=1.0) for _ in range(14)]
        latest = sensor.read_latest(max_age_s=0.5)
    assert all(f.image is not None and f.image.shape == (240, 320, 3) and f.image.dtype == np.uint8 for f in frames)
    seqs = [f.seq for f in frames]
    assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)
    dt_s = np.diff([f.t_ns for f in frames]) / 1e9
    assert 0.8 / 25 < float(np.median(dt_s)) < 1.25 / 25
    assert latest.seq >= frames[-1].seq
    # RGB order: the delivered no-contact frame matches the fixture (JPEG-compressed by MJPG)
    ref = cv2.imread(str(gelsight_fixtures / "nocontact_rgb.png"))[..., ::-1].astype(float)
    even = next(f for f in frames if f.seq % 2 == 0 and f.image is not None)
    assert even.image is not None
    assert float(np.abs(even.image.astype(float) - ref).mean()) < 6.0
    assert not sensor.connected


def test_raw_frames_get_the_feats_crop(tmp_path: Path, gelsight_fixtures: Path) -> None:
    frames = _fixture_frames(gelsight_fixtures)[:4]
    video = _write_video(tmp_path / "raw.avi", frames, size=(640, 480))
    sensor = GelSightMini("tactile", GelSightSettings(source=str(video), raw=True))
    with sensor:
        f = sensor.read(timeout_s=1.0)
    assert f.image is not None and f.image.shape == (240, 320, 3)
    cap = cv2.VideoCapture(str(video))
    ok, first = cap.read()
    cap.release()
    assert ok
    assert np.array_equal(f.image, feats_crop(first, bgr=True))


def test_image_sequence_source_and_end_of_stream(tmp_path: Path, gelsight_fixtures: Path) -> None:
    for i, f in enumerate(_fixture_frames(gelsight_fixtures)[:3]):
        cv2.imwrite(str(tmp_path / f"frame_{i:03d}.png"), f)
    sensor = GelSightMini("tactile", GelSightSettings(source=str(tmp_path / "frame_%03d.png"), raw=False))
    with sensor:
        got = [sensor.read(timeout_s=1.0) for _ in range(3)]
        assert [g.seq for g in got] == [0, 1, 2]
        ref = cv2.imread(str(tmp_path / "frame_001.png"))[..., ::-1]
        assert got[1].image is not None and np.array_equal(got[1].image, ref)  # PNG: lossless
        with pytest.raises(DeviceError, match="no new sample"):
            sensor.read(timeout_s=0.3)
        deadline = time.monotonic() + 1.0
        while sensor.error is None and time.monotonic() < deadline:
            time.sleep(0.01)
        assert sensor.error is not None and "stopped delivering" in sensor.error


def test_found_by_name_in_by_id(tmp_path: Path, gelsight_fixtures: Path) -> None:
    by_id = tmp_path / "by-id"
    by_id.mkdir()
    video = _write_video(tmp_path / "gs.avi", _fixture_frames(gelsight_fixtures)[:4])
    (by_id / "usb-Intel_RealSense_D405-video-index0").symlink_to(video)
    (by_id / "usb-GelSight_Inc_GelSight_Mini_R0B_28J3-CWXU-video-index1").symlink_to(video)
    (by_id / "usb-GelSight_Inc_GelSight_Mini_R0B_28J3-CWXU-video-index0").symlink_to(video)
    path = find_gelsight_device("GelSight", by_id)
    assert path.endswith("GelSight_Mini_R0B_28J3-CWXU-video-index0")
    # the by-id link is opened through the same VideoCapture path
    sensor = GelSightMini("tactile", GelSightSettings(source=path, raw=False))
    with sensor:
        assert sensor.read(timeout_s=1.0).image is not None


def test_missing_camera_fails_clearly(tmp_path: Path) -> None:
    by_id = tmp_path / "by-id"
    by_id.mkdir()
    (by_id / "usb-Intel_RealSense_D405-video-index0").touch()
    with pytest.raises(DeviceError, match=r"no V4L2 device named like 'GelSight'.*RealSense.*Plug the GelSight Mini"):
        GelSightMini("tactile", GelSightSettings(by_id_dir=str(by_id))).connect()
    with pytest.raises(DeviceError, match="does not exist"):
        GelSightMini("tactile", GelSightSettings(source=str(tmp_path / "none.avi"))).connect()
    with pytest.raises(DeviceError, match="cannot open GelSight source"):
        GelSightMini("tactile", GelSightSettings(source="/dev/video-not-there-97")).connect()


def test_settings_via_registry_forbid_unknown_fields() -> None:
    factory = driver_factory("tactile", "gelsight_mini")
    sensor = factory("rig.tactile", {"source": "/dev/video3", "rate_hz": 25})
    assert isinstance(sensor, GelSightMini) and sensor.rate_hz == 25.0
    with pytest.raises(ConfigurationError, match="serial"):
        factory("rig.tactile", {"serial": "abc"})
    with pytest.raises(ConfigurationError, match="rate_hz"):
        GelSightMini.from_settings("t", {"rate_hz": -1})
