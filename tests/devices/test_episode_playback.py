"""A recorded episode played through the real RealSense and GelSight drivers' file paths, at its rates."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest

from farm_core.devices.emulators.episode_playback import MANIFEST, PlaybackMedia, prepare_playback
from farm_core.devices.emulators.pose_track import PoseTrack
from farm_core.devices.gelsight import GelSightMini
from farm_core.devices.realsense import RealSenseCamera
from farm_core.recording import channels as ch
from farm_core.recording.reader import EpisodeData, read_episode


@pytest.fixture(scope="module")
def media(emulated_source_episode: Path, tmp_path_factory: pytest.TempPathFactory) -> PlaybackMedia:
    return prepare_playback(emulated_source_episode, tmp_path_factory.mktemp("playback"), max_seconds=1.5)


@pytest.fixture(scope="module")
def episode(emulated_source_episode: Path) -> EpisodeData:
    return read_episode(emulated_source_episode)


def _measured_rate(dev: RealSenseCamera | GelSightMini, seconds: float) -> tuple[float, list[np.ndarray]]:
    frames = [dev.read(timeout_s=2.0)]
    t0 = time.monotonic()
    while time.monotonic() - t0 < seconds:
        frames.append(dev.read(timeout_s=2.0))
    # the median period: a loop's restart (librealsense reopens the file) is one long gap, not the rate
    period_s = float(np.median(np.diff([f.t_ns for f in frames]))) * 1e-9
    return 1.0 / period_s, [np.asarray(f.image) for f in frames]


def test_media_keep_the_episodes_sizes_and_rates_and_are_reused(media: PlaybackMedia, tmp_path: Path) -> None:
    assert (media.camera_width, media.camera_height, media.camera_fps) == (212, 120, 30)
    assert media.tactile_rate_hz == pytest.approx(25.0, rel=0.02)
    assert media.pose_rate_hz == pytest.approx(120.0, rel=0.02)
    assert media.duration_s == pytest.approx(1.5, abs=0.05)
    folder = Path(media.camera_file).parent
    stamp = (folder / MANIFEST).stat().st_mtime_ns, Path(media.camera_file).stat().st_mtime_ns
    t0 = time.monotonic()
    again = prepare_playback(media.episode_mcap, folder, max_seconds=1.5)
    assert again == media and time.monotonic() - t0 < 5.0  # read back, not written again
    assert ((folder / MANIFEST).stat().st_mtime_ns, Path(media.camera_file).stat().st_mtime_ns) == stamp
    other = prepare_playback(media.episode_mcap, tmp_path, max_seconds=0.5)  # another length: new files
    assert other.duration_s == pytest.approx(0.5, abs=0.05) and other.camera_file != media.camera_file


def test_the_realsense_driver_plays_the_episodes_wrist_frames_at_their_rate(
    media: PlaybackMedia, episode: EpisodeData
) -> None:
    settings = {
        "serial": media.camera_serial,
        "playback_file": media.camera_file,
        "width": media.camera_width,
        "height": media.camera_height,
        "fps": media.camera_fps,
    }
    recorded = episode.stream(ch.TOPIC_CAMERA).images(range(45))
    with RealSenseCamera.from_settings("emu.camera", settings) as cam:
        rate, frames = _measured_rate(cam, 1.0)
    assert rate == pytest.approx(30.0, rel=0.15)
    # a RealSense recording keeps raw pixels: every frame played is one of the episode's, in order
    indices = [int(np.argmin([np.abs(r.astype(int) - f).mean() for r in recorded])) for f in frames]
    assert all(np.array_equal(frames[k], recorded[i]) for k, i in enumerate(indices))
    steps = np.diff(indices)
    assert np.all((steps >= 1) | (steps < -20)), indices  # forward, or round the loop


def test_the_gelsight_driver_plays_the_episodes_tactile_frames_at_their_rate(
    media: PlaybackMedia, episode: EpisodeData
) -> None:
    settings = {"source": media.tactile_source, "raw": False, "loop": True, "rate_hz": media.tactile_rate_hz}
    recorded = episode.stream(ch.TOPIC_TACTILE)
    with GelSightMini.from_settings("emu.tactile", settings) as gel:
        first = np.asarray(gel.read(timeout_s=2.0).image)
        rate, frames = _measured_rate(gel, 2.0)  # longer than the 1.5 s played: the sequence loops
    assert rate == pytest.approx(25.0, rel=0.1)
    n_played = round(1.5 * 25)
    played = [recorded.image(i) for i in range(n_played + 1)]
    assert any(np.array_equal(first, p) for p in played[:3])  # the same JPEG decoded the same way
    assert all(any(np.array_equal(f, p) for p in played) for f in frames)
    assert len(frames) > n_played  # it went round the loop


def test_the_pose_track_holds_each_recorded_pose_and_loops(media: PlaybackMedia, episode: EpisodeData) -> None:
    track = PoseTrack(media.pose_file)
    pose = episode.stream(ch.TOPIC_POSE)
    t_s = (pose.t_ns - pose.t_ns[0]) * 1e-9
    for i in (0, 10, 100):
        position, quat, tracked = track.pose_at(float(t_s[i]) + 1e-4)
        assert np.allclose(position, pose.fields["position_m"][i]) and tracked
        assert np.allclose(quat, pose.fields["quaternion_xyzw"][i])
        assert np.allclose(track.pose_at(float(t_s[i]) + 1e-4 + track.period_s)[0], position)
    assert track.period_s == pytest.approx(1.5 + 1 / 120, abs=0.01)
