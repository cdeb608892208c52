"""Synchronisation to the tactile clock on episodes with known signals."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from farm_core.datasets.sync import SyncConfig, nearest_indices, synchronize
from farm_core.errors import ConfigurationError, DataError
from farm_core.recording import channels as ch
from farm_core.recording.reader import EpisodeData, StreamData

MS = 1_000_000


def _grid(fz_total: float) -> np.ndarray:
    g = np.zeros((3, 24, 32), np.float32)
    g[2] = fz_total / g[2].size
    return g


def make_episode(
    duration_s: float = 4.0, contact: tuple[float, float] = (1.5, 2.5), move_at_s: float = 1.0
) -> EpisodeData:
    """Tactile 25 Hz, camera 30 Hz, pose 120 Hz moving along x after ``move_at_s`` while rotating about z,
    ArUco width 30 Hz shrinking linearly, force grids in contact between ``contact`` seconds."""
    t_tac = np.arange(0, duration_s, 0.04)
    t_cam = np.arange(0.005, duration_s, 1 / 30)
    t_pose = np.arange(0.0, duration_s + 0.01, 1 / 120)
    tac_ns = np.rint(t_tac * 1e9).astype(np.int64)
    cam_ns = np.rint(t_cam * 1e9).astype(np.int64)
    pose_ns = np.rint(t_pose * 1e9).astype(np.int64)
    x = np.clip(t_pose - move_at_s, 0, None) * 0.1
    pos = np.stack([x, np.zeros_like(x), np.full_like(x, 0.3)], axis=1)
    rot = Rotation.from_euler("z", (t_pose * 0.5)[:, None]).as_matrix()
    fz = np.where((t_tac >= contact[0]) & (t_tac <= contact[1]), -3.0, 0.0)
    streams = {
        ch.TOPIC_TACTILE: StreamData(ch.TOPIC_TACTILE, "foxglove.CompressedImage", tac_ns, blobs=[b""] * len(tac_ns)),
        ch.TOPIC_CAMERA: StreamData(ch.TOPIC_CAMERA, "foxglove.CompressedImage", cam_ns, blobs=[b""] * len(cam_ns)),
        ch.TOPIC_FORCE_GT: StreamData(
            ch.TOPIC_FORCE_GT, "foxglove.Grid", tac_ns, fields={"grid": np.stack([_grid(f) for f in fz])}
        ),
        ch.TOPIC_POSE: StreamData(
            ch.TOPIC_POSE, "foxglove.PoseInFrame", pose_ns, fields={"position_m": pos, "rotation": rot}
        ),
        ch.TOPIC_WIDTH: StreamData(
            ch.TOPIC_WIDTH,
            "farm.Width",
            cam_ns,
            fields={"width_m": 0.08 - 0.01 * t_cam, "detected": np.ones(len(cam_ns), bool)},
        ),
    }
    return EpisodeData(path=Path("synthetic"), meta=None, streams=streams, truncated=False, anchor={})


def test_nearest_within_tolerance() -> None:
    t = np.array([0, 10, 20, 30]) * MS
    idx, ok = nearest_indices(np.array([1, 14, 16, 29, 45]) * MS, t, 5 * MS)
    assert idx.tolist() == [0, 1, 2, 3, 3]
    assert ok.tolist() == [True, True, True, True, False]


def test_interpolation_and_rotation_without_trimming() -> None:
    ep = make_episode()
    s = synchronize(ep, SyncConfig(trim_idle=False))
    t = s.t_ns / 1e9
    assert len(s) == 100 and s.sources == {"force": "gt", "width": "aruco"}
    np.testing.assert_allclose(s.position_m[:, 0], np.clip(t - 1.0, 0, None) * 0.1, atol=2e-4)
    np.testing.assert_allclose(s.width_m[1:], 0.08 - 0.01 * t[1:], atol=1e-9)
    assert s.width_m[0] == pytest.approx(0.08 - 0.01 * 0.005)  # before the first sample: held (within tolerance)
    expect_R = Rotation.from_euler("z", (t * 0.5)[:, None]).as_matrix()
    np.testing.assert_allclose(s.rotation, expect_R, atol=1e-9)
    np.testing.assert_allclose(s.rot6d, np.concatenate([expect_R[:, :, 0], expect_R[:, :, 1]], axis=1), atol=1e-9)
    # camera: nearest frame, never further than the tolerance
    cam_t = ep.streams[ch.TOPIC_CAMERA].t_ns[s.camera_index]
    assert np.max(np.abs(cam_t - s.t_ns)) <= 17 * MS
    assert s.force_z_n is not None
    np.testing.assert_allclose(s.force_z_n[(t >= 1.5) & (t <= 2.5)], -3.0, rtol=1e-5)


def test_trimming_and_subsampling() -> None:
    ep = make_episode(duration_s=6.0, contact=(2.0, 3.0), move_at_s=1.5)
    cfg = SyncConfig(start_margin_s=0.5, end_margin_s=1.0)
    s = synchronize(ep, cfg)
    t = s.t_ns / 1e9
    # motion beyond idle_motion_m (5 mm at 0.1 m/s) begins at 1.55 s; keep 0.5 s before it
    assert t[0] == pytest.approx(1.08, abs=0.041)
    # last contact at 3.0 s, keep 1.0 s after it
    assert t[-1] == pytest.approx(4.0, abs=0.041)
    sub = synchronize(ep, SyncConfig(start_margin_s=0.5, end_margin_s=1.0, subsample=3))
    np.testing.assert_array_equal(sub.t_ns, s.t_ns[::3])
    assert s.report["trimmed_start"] > 0 and s.report["trimmed_end"] > 0


def test_gaps_and_missing_streams_fail_clearly() -> None:
    ep = make_episode()
    pose = ep.streams[ch.TOPIC_POSE]
    keep = (pose.t_ns < 1.0e9) | (pose.t_ns > 3.0e9)  # the tracker lost the gripper for 2 s
    ep.streams[ch.TOPIC_POSE] = StreamData(
        pose.topic, pose.schema, pose.t_ns[keep], {k: v[keep] for k, v in pose.fields.items()}
    )
    with pytest.raises(DataError, match="cannot be synchronised"):
        synchronize(ep, SyncConfig(trim_idle=False))
    loose = synchronize(ep, SyncConfig(trim_idle=False, max_invalid_fraction=0.6))
    assert loose.report["unmatched"]["pose"] == 51 and len(loose) == 49  # steps 1.00 .. 3.00 s
    del ep.streams[ch.TOPIC_CAMERA]
    with pytest.raises(DataError, match="no '/camera/wrist' stream"):
        synchronize(ep)
    ep2 = make_episode()
    del ep2.streams[ch.TOPIC_WIDTH]
    with pytest.raises(DataError, match="neither an ArUco width nor a gripper"):
        synchronize(ep2)
    with pytest.raises(DataError, match="no FEATS force stream"):
        synchronize(make_episode(), SyncConfig(force_source="feats"))
    with pytest.raises(ConfigurationError):
        SyncConfig(subsample=0)
