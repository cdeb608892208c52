"""The recorder on the simulated rig: streams at native rates into MCAP, save/discard, bad input."""

from __future__ import annotations

import json
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from farm_core.errors import ConfigurationError, DataError, DeviceError
from farm_core.recording import Recorder, RecorderConfig, read_episode, read_meta, scan_episodes
from farm_core.recording import channels as ch
from farm_core.rig import Rig, RigConfig, build_rig
from sim.rig import sim_world


def small_rig(**sim: Any) -> Rig:
    settings = {"camera_width": 212, "camera_height": 120, **sim}
    return build_rig(RigConfig(name="sim-test", kind="sim", sim=settings))


@pytest.fixture()
def rig() -> Iterator[Rig]:
    r = small_rig()
    r.connect()
    yield r
    r.disconnect()
    sim_world(r).close()


def record_pumped(rig: Rig, root: Path, seconds: float, **start: Any) -> Recorder:
    """A pump-mode recorder fed after every physics step of the synchronously stepped world."""
    rec = Recorder(rig, root, RecorderConfig(required=("camera", "tactile", "pose")), mode="pump")
    world = sim_world(rig)
    rec.start(task=start.pop("task", "plant"), operator="tester", **start)
    hook = world.add_post_step_hook(lambda w: rec.pump())
    try:
        world.step_for(seconds)
    finally:
        world.remove_hook(hook)
    return rec


def test_records_every_stream_at_native_rate(rig: Rig, tmp_path: Path) -> None:
    world = sim_world(rig)
    rec = record_pumped(rig, tmp_path, 1.0)
    live = rec.live_stats()
    assert live["tactile"].count >= 24 and live["tactile"].dropped_frames == 0
    # an application stream (the expert's targets)
    t_target = world.now_ns()
    rec.log_values("expert", t_target, {"pose9": np.arange(9.0), "width_m": 0.05, "force_n": -1.5})
    assert rig.pose is not None
    last_pose = rig.pose.read_latest(10.0)
    t0 = time.perf_counter()
    meta = rec.save()
    save_s = time.perf_counter() - t0
    assert save_s < 1.0
    assert meta.status == "complete" and meta.task == "plant" and meta.operator == "tester"
    on_disk = read_meta(tmp_path / meta.episode_id)
    assert on_disk.status == "complete"
    expect = {"camera": 30, "tactile": 25, "pose": 120, "gripper": 50, "arm": 100}
    for name, n in expect.items():
        st = on_disk.streams[name]
        assert abs(st.count - n) <= 1, (name, st.count)
        assert st.dropped_frames == 0, (name, st)
        assert st.rate_hz == pytest.approx(n, rel=0.05)
        # the world steps in 2 ms, so a period is quantised to whole steps
        assert 1000 / n - 2.01 <= st.largest_gap_ms <= 1000 / n + 2.01
    assert on_disk.streams["targets/expert"].count == 1
    assert 0.9 < on_disk.duration_s < 1.2

    ep = read_episode(tmp_path / meta.episode_id)
    assert not ep.truncated
    cam = ep.stream(ch.TOPIC_CAMERA)
    assert len(cam) == on_disk.streams["camera"].count
    assert cam.image(0).shape == (120, 212, 3)
    assert cam.images(range(3), size=(96, 96)).shape == (3, 96, 96, 3)
    tac = ep.stream(ch.TOPIC_TACTILE)
    assert tac.image(0).shape == (240, 320, 3)
    gt = ep.stream(ch.TOPIC_FORCE_GT)
    assert gt.fields["grid"].shape == (len(tac), 3, 24, 32)
    np.testing.assert_array_equal(gt.t_ns, tac.t_ns)
    # capture times come back exactly on the rig clock
    pose = ep.stream(ch.TOPIC_POSE)
    assert pose.t_ns[-1] == last_pose.t_ns
    np.testing.assert_allclose(pose.fields["position_m"][-1], last_pose.position_m, atol=1e-12)
    np.testing.assert_allclose(pose.fields["rotation"][-1], last_pose.rotation, atol=1e-9)
    assert np.all(np.diff(pose.t_ns) > 0)
    grip = ep.stream(ch.TOPIC_GRIPPER)
    assert grip.fields["width_m"].shape == (len(grip),) and grip.fields["torque_enabled"].dtype == bool
    tgt = ep.stream("/targets/expert")
    assert tgt.t_ns.tolist() == [t_target]
    np.testing.assert_array_equal(tgt.fields["pose9"][0], np.arange(9.0))
    assert tgt.fields["force_n"][0] == -1.5
    # the MCAP alone (without episode.json) carries its time anchor in a metadata record
    lone = tmp_path / "lone" / "copy.mcap"
    lone.parent.mkdir()
    lone.write_bytes((tmp_path / meta.episode_id / "episode.mcap").read_bytes())
    alone = read_episode(lone)
    assert alone.meta is None
    np.testing.assert_array_equal(alone.stream(ch.TOPIC_POSE).t_ns, pose.t_ns)
    # schemas are Foxglove's for images, grids and poses
    assert cam.schema == "foxglove.CompressedImage" and gt.schema == "foxglove.Grid"
    assert pose.schema == "foxglove.PoseInFrame" and grip.schema == "farm.GripperState"


def test_discard_and_state_errors(rig: Rig, tmp_path: Path) -> None:
    rec = record_pumped(rig, tmp_path, 0.2)
    folder = rec.episode_folder
    assert folder is not None and folder.is_dir()
    with pytest.raises(DataError, match="still recording"):
        rec.start(task="plant")
    rec.discard()
    assert not folder.exists()
    with pytest.raises(DataError, match="no episode"):
        rec.save()
    # the next episode gets a fresh id; stop() saves an open episode rather than losing it
    rec2 = record_pumped(rig, tmp_path, 0.2)
    meta = rec2.stop()
    assert meta is not None and meta.status == "complete"
    assert [m.episode_id for m in scan_episodes(tmp_path)] == [meta.episode_id]


def test_missing_stream_fails_clearly(tmp_path: Path) -> None:
    r = small_rig()
    r.camera = None
    with pytest.raises(ConfigurationError, match="lacks required stream"):
        Recorder(r, tmp_path, RecorderConfig(required=("camera", "tactile")))
    sim_world(r).close()
    # connected but silent (nobody steps the world): start fails naming the streams, and leaves nothing
    r2 = small_rig()
    r2.connect()
    try:
        rec = Recorder(r2, tmp_path, RecorderConfig(required=("tactile", "pose"), first_sample_timeout_s=0.3))
        with pytest.raises(DeviceError, match="tactile, pose delivered no sample"):
            rec.start(task="plant")
        assert list(tmp_path.iterdir()) == []
    finally:
        r2.disconnect()
        sim_world(r2).close()


def test_corrupted_mcap_is_reported(rig: Rig, tmp_path: Path) -> None:
    meta = record_pumped(rig, tmp_path, 0.5).save()
    folder = tmp_path / meta.episode_id
    path = folder / "episode.mcap"
    good = path.read_bytes()
    damaged = bytearray(good)
    mid = len(good) // 2
    damaged[mid : mid + 64] = bytes(64)
    path.write_bytes(bytes(damaged))
    with pytest.raises(DataError, match="corrupted"):
        read_episode(folder)
    path.write_bytes(good[: len(good) * 2 // 3])
    with pytest.raises(DataError, match="ends early"):
        read_episode(folder)
    (folder / "episode.json").write_text("{not json")
    with pytest.raises(DataError, match="not valid episode metadata"):
        read_episode(folder)
    assert json.loads(json.dumps(meta.to_dict()))["status"] == "complete"


def test_thread_mode_on_the_realtime_rig_taps_every_sample(tmp_path: Path) -> None:
    r = small_rig(realtime=True)
    r.connect()  # starts the real-time thread
    try:
        assert r.pose is not None
        rec = Recorder(r, tmp_path, RecorderConfig(required=("camera", "tactile", "pose", "gripper")))
        rec.start(task="plant", operator="rt")
        published_before = r.pose.sample_count
        time.sleep(1.5)
        meta = rec.save()
        published_during = r.pose.sample_count - published_before
    finally:
        r.disconnect()
        sim_world(r).close()
    for name in ("camera", "tactile", "pose", "gripper", "arm"):
        st = meta.streams[name]
        assert st.count > 0 and st.dropped_frames == 0, (name, st)
    ep = read_episode(tmp_path / meta.episode_id)
    pose = ep.stream(ch.TOPIC_POSE)
    assert len(pose) == meta.streams["pose"].count
    assert meta.streams["pose"].count <= published_during
    assert np.all(np.diff(pose.t_ns) > 0)


def test_feats_force_is_estimated_while_recording(rig: Rig, tmp_path: Path) -> None:
    """The derived FEATS stream (the real network and pipeline; untrained weights) on every tactile frame."""
    import torch

    from farm_core.force.estimator import ForceEstimator
    from farm_core.force.network import FeatsUNet
    from farm_core.force.normalization import ForceNormalization
    from farm_core.force.pipeline import TactileForcePipeline
    from farm_core.recording.derived import feats_force_stream

    torch.manual_seed(0)
    est = ForceEstimator(FeatsUNet(), ForceNormalization((-0.05, -0.05, -0.3), (0.05, 0.05, 0.0)), backend="eager")
    pipeline = TactileForcePipeline(est)
    world = sim_world(rig)
    rec = Recorder(rig, tmp_path, RecorderConfig(required=("tactile",)), [feats_force_stream(pipeline)], mode="pump")
    rec.start(task="plant")
    hook = world.add_post_step_hook(lambda w: rec.pump())
    world.step_for(0.1)  # FEATS on a busy CPU takes about a second per frame: a few frames only
    world.remove_hook(hook)
    meta = rec.save()
    assert meta.streams["force"].count == meta.streams["tactile"].count >= 3
    assert meta.streams["force"].dropped_frames == 0
    # what computed the force is in episode.json: here a network built in memory, not a weights file
    stored = read_meta(tmp_path / meta.episode_id).derived["force"]
    assert stored["estimator"] == "FEATS" and stored["weights"] is None and stored["shear"] == "network"
    ep = read_episode(tmp_path / meta.episode_id)
    force = ep.stream(ch.TOPIC_FORCE)
    total = ep.stream(ch.TOPIC_FORCE_TOTAL)
    np.testing.assert_array_equal(force.t_ns, ep.stream(ch.TOPIC_TACTILE).t_ns)
    grid = force.fields["grid"]
    assert grid.shape == (len(force), 3, 24, 32)
    np.testing.assert_allclose(total.fields["fz_n"], grid[:, 2].reshape(len(force), -1).sum(1), rtol=1e-4)
    assert force.schema == "foxglove.Grid" and total.schema == "farm.ForceTotal"
