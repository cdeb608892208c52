"""A recorded episode turned into what the emulated rig's sensors play: a RealSense recording, a GelSight
image sequence and a tracker pose track.

The emulated rig drives the real drivers through the inputs a real device's driver also reads, each at
the rate the episode recorded it:

* the wrist camera's frames become a librealsense recording (``camera.db3``) that
  :class:`~farm_core.devices.realsense.RealSenseCamera` plays through its pipeline (``playback_file``);
* the tactile frames (FEATS crops, JPEG in the episode) become a lossless image sequence
  (``tactile/%05d.png``) that :class:`~farm_core.devices.gelsight.GelSightMini` reads through
  ``cv2.VideoCapture`` (``source``), so that the driver delivers the very pixels the episode's reader
  decodes (OpenCV's video decoder would decode the JPEG bytes slightly differently);
* the tracked poses become ``pose.npz`` (times in s from the first sample, positions in m, quaternions
  x, y, z, w, tracking flags), which the NatNet emulator streams
  (:class:`~farm_core.devices.emulators.pose_track.PoseTrack`).

:func:`prepare_playback` writes the three into a folder once and reuses them while the episode's file is
unchanged (``playback.json`` names the episode file, its size and modification time).
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt

from farm_core.errors import DataError
from farm_core.recording import channels as ch
from farm_core.recording.reader import StreamData, read_episode

MANIFEST = "playback.json"
CAMERA_FILE = "camera.db3"
TACTILE_DIR = "tactile"
TACTILE_PATTERN = "%05d.png"
POSE_FILE = "pose.npz"
#: the serial number the emulated D405's recording identifies as
EMULATED_CAMERA_SERIAL = "000000000405"


@dataclass(frozen=True)
class PlaybackMedia:
    """The files one episode plays from, with the rates (Hz) and sizes (px) the episode recorded."""

    episode_mcap: str
    camera_file: str
    camera_width: int
    camera_height: int
    camera_fps: int
    camera_serial: str
    tactile_source: str
    tactile_rate_hz: float
    pose_file: str
    pose_rate_hz: float
    duration_s: float


def _rate_hz(t_ns: npt.NDArray[np.int64], what: str) -> float:
    if len(t_ns) < 2 or t_ns[-1] <= t_ns[0]:
        raise DataError(f"the episode's {what} stream has fewer than two samples: it cannot be played back")
    return float((len(t_ns) - 1) / ((t_ns[-1] - t_ns[0]) * 1e-9))


def _first(stream: StreamData, max_seconds: float | None) -> int:
    """How many samples of ``stream`` lie within ``max_seconds`` of its first one (all when None)."""
    if max_seconds is None:
        return len(stream)
    limit = stream.t_ns[0] + int(max_seconds * 1e9)
    return max(2, int(np.searchsorted(stream.t_ns, limit, side="right")))


def _source_stamp(mcap: Path) -> dict[str, Any]:
    st = mcap.stat()
    return {"episode_mcap": str(mcap.resolve()), "size": st.st_size, "mtime_ns": st.st_mtime_ns}


def _cached(out_dir: Path, stamp: dict[str, Any], max_seconds: float | None) -> PlaybackMedia | None:
    manifest = out_dir / MANIFEST
    if not manifest.is_file():
        return None
    try:
        data = json.loads(manifest.read_text())
    except (OSError, json.JSONDecodeError):
        return None
    if data.get("source") != stamp or data.get("max_seconds") != max_seconds:
        return None
    media = PlaybackMedia(**data["media"])
    if not all(Path(p).exists() for p in (media.camera_file, media.pose_file, Path(media.tactile_source).parent)):
        return None
    return media


def _write_tactile(stream: StreamData, n: int, folder: Path) -> str:
    folder.mkdir(parents=True, exist_ok=True)
    for old in folder.glob("*.png"):
        old.unlink()
    for i in range(n):
        bgr = cv2.cvtColor(stream.image(i), cv2.COLOR_RGB2BGR)
        if not cv2.imwrite(str(folder / (TACTILE_PATTERN % i)), bgr, [cv2.IMWRITE_PNG_COMPRESSION, 1]):
            raise DataError(f"cannot write the tactile playback frame {i} into {folder}")
    return str(folder / TACTILE_PATTERN)


def _write_pose(pose: StreamData, status: StreamData | None, n: int, path: Path) -> None:
    t_s = (pose.t_ns[:n] - pose.t_ns[0]) * 1e-9
    tracked = np.ones(n, dtype=bool)
    if status is not None and "tracked" in status.fields and len(status) >= n:
        tracked = status.fields["tracked"][:n].astype(bool)
    np.savez(
        path,
        t_s=t_s.astype(np.float64),
        position_m=pose.fields["position_m"][:n].astype(np.float64),
        quaternion_xyzw=pose.fields["quaternion_xyzw"][:n].astype(np.float64),
        tracked=tracked,
    )


def prepare_playback(episode: str | Path, out_dir: str | Path, max_seconds: float | None = None) -> PlaybackMedia:
    """Write (or reuse) the playback media of ``episode`` (a folder or its MCAP) under ``out_dir``.

    ``max_seconds`` keeps only the episode's first seconds of each stream (a RealSense recording stores
    raw frames: 848x480 at 30 Hz is about 37 MB a second). Writing the camera recording takes as long as
    the frames last. Raises :class:`DataError` when the episode lacks a camera, tactile or pose stream.
    """
    out = Path(out_dir)
    data = read_episode(episode, [ch.TOPIC_CAMERA, ch.TOPIC_TACTILE, ch.TOPIC_POSE, ch.TOPIC_POSE_STATUS])
    mcap = data.path / data.meta.mcap if data.meta is not None else Path(episode)
    stamp = _source_stamp(mcap)
    cached = _cached(out, stamp, max_seconds)
    if cached is not None:
        return cached
    camera, tactile, pose = (data.stream(t) for t in (ch.TOPIC_CAMERA, ch.TOPIC_TACTILE, ch.TOPIC_POSE))
    status = data.streams.get(ch.TOPIC_POSE_STATUS)
    out.mkdir(parents=True, exist_ok=True)
    (out / MANIFEST).unlink(missing_ok=True)  # a half-written set must not be taken for a finished one
    n_cam, n_tac, n_pose = _first(camera, max_seconds), _first(tactile, max_seconds), _first(pose, max_seconds)
    first = camera.image(0)
    fps = max(1, round(_rate_hz(camera.t_ns[:n_cam], "camera")))
    from farm_core.devices.emulators.realsense_bag import write_frames

    h, w = first.shape[:2]
    write_frames(
        out / CAMERA_FILE,
        (camera.image(i) for i in range(n_cam)),
        serial=EMULATED_CAMERA_SERIAL,
        width=w,
        height=h,
        fps=fps,
    )
    tactile_source = _write_tactile(tactile, n_tac, out / TACTILE_DIR)
    _write_pose(pose, status, n_pose, out / POSE_FILE)
    media = PlaybackMedia(
        episode_mcap=str(mcap.resolve()),
        camera_file=str((out / CAMERA_FILE).resolve()),
        camera_width=int(w),
        camera_height=int(h),
        camera_fps=int(fps),
        camera_serial=EMULATED_CAMERA_SERIAL,
        tactile_source=str(Path(tactile_source).resolve()),
        tactile_rate_hz=_rate_hz(tactile.t_ns[:n_tac], "tactile"),
        pose_file=str((out / POSE_FILE).resolve()),
        pose_rate_hz=_rate_hz(pose.t_ns[:n_pose], "pose"),
        duration_s=float((camera.t_ns[n_cam - 1] - camera.t_ns[0]) * 1e-9),
    )
    manifest = {"source": stamp, "max_seconds": max_seconds, "media": asdict(media)}
    (out / MANIFEST).write_text(json.dumps(manifest, indent=2))
    return media
