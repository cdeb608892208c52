"""Datasets per variant from episodes recorded on the simulated rig, their bad inputs, and the LeRobot export."""

from __future__ import annotations

import json
from pathlib import Path

import imageio.v3 as iio
import numpy as np
import pyarrow.parquet as pq
import pytest

from farm_core.datasets.build import BuildConfig, build_dataset
from farm_core.datasets.images import resize_area
from farm_core.datasets.lerobot_export import ExportConfig, export_lerobot
from farm_core.datasets.schema import (
    ACTION,
    ACTION_NAMES,
    FORCE_IMAGE,
    IMAGE,
    STATE,
    STATE_NAMES,
    TACTILE_IMAGE,
    check_variant,
)
from farm_core.datasets.store import open_dataset
from farm_core.datasets.sync import SyncConfig, synchronize
from farm_core.datasets.training import WindowDataset
from farm_core.errors import ConfigurationError, DataError
from farm_core.eval.demos import demo_context
from farm_core.recording import Recorder, RecorderConfig, read_episode, read_meta
from farm_core.recording.channels import TOPIC_CAMERA
from farm_core.rig import RigConfig, build_rig
from sim.rig import sim_world


def _record(root: Path, tasks: list[str]) -> None:
    """Episodes on the simulated rig: the arm moves 6 cm along y and the gripper closes half way."""
    rig = build_rig(RigConfig(name="sim-ds", kind="sim", sim={"camera_width": 212, "camera_height": 120}))
    rig.connect()
    world = sim_world(rig)
    rec = Recorder(rig, root, RecorderConfig(required=("camera", "tactile", "pose")), mode="pump")
    world.add_post_step_hook(lambda w: rec.pump())
    assert rig.gripper is not None
    try:
        for i, task in enumerate(tasks):
            world.reset(i)
            T = world.ee_pose()
            rec.start(task=task, operator="test")
            world.step_for(0.6)  # idle start
            for k in range(20):
                T2 = T.copy()
                T2[1, 3] += 0.003 * (k + 1)
                world.set_ee_target(T2)
                world.step_for(0.04)
            rig.gripper.set_goal_position(world.config.ticks_max // 2)
            world.step_for(0.6)
            rec.save()
    finally:
        rec.stop()
        rig.disconnect()
        world.close()


@pytest.fixture(scope="module")
def episodes(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("episodes")
    _record(root / "plant", ["plant", "plant"])
    _record(root / "mixed", ["plant", "grape"])
    return root


@pytest.mark.parametrize("variant_name", ["farm", "force-aware", "tactile-aware", "vision-only"])
def test_build_each_variant(episodes: Path, tmp_path: Path, variant_name: str) -> None:
    variant = check_variant(variant_name)
    res = build_dataset(variant, episodes / "plant", tmp_path / variant)
    ds = open_dataset(tmp_path / variant)
    assert ds.variant == variant and ds.task == "plant" and ds.n_episodes == 2
    assert res.n_steps == ds.n_steps and ds.sync["reference"] == "/tactile/image"
    assert set(ds.features) == {IMAGE, STATE, ACTION} | {
        "farm": {FORCE_IMAGE},
        "tactile-aware": {TACTILE_IMAGE},
    }.get(variant, set())
    state = ds.load(STATE)
    action = ds.load(ACTION)
    assert state.shape[1] == len(STATE_NAMES[variant]) and action.shape[1] == len(ACTION_NAMES[variant])
    assert ds.load(IMAGE).shape[1:] == (96, 96, 3)
    # the action is the next synchronised state, component by component; the last step repeats itself
    names_s, names_a = STATE_NAMES[variant], ACTION_NAMES[variant]
    ends = ds.episode_ends
    s0, e0 = 0, int(ends[0])
    for j, name in enumerate(names_a):
        i = names_s.index(name)
        np.testing.assert_array_equal(action[s0 : e0 - 1, j], state[s0 + 1 : e0, i])
        assert action[e0 - 1, j] == state[e0 - 1, i]
    # trimming removed most of the idle start (0.6 s idle, 0.5 s margin) and the pose moved along y
    assert all(r["trimmed_start"] >= 1 for r in res.episodes)
    y = state[s0:e0, names_s.index("y")]
    assert y[-1] - y[0] == pytest.approx(0.06, abs=0.01)
    if variant == "vision-only":
        closed = state[:, names_s.index("gripper_closed")]
        assert set(np.unique(closed)) <= {0.0, 1.0}
    if variant in ("farm", "force-aware"):
        assert res.episodes[0]["sources"]["force"] == "gt"  # no FEATS stream was recorded
    wd = WindowDataset(tmp_path / variant)
    sample = wd[len(wd) - 1]
    assert sample[ACTION].shape == (32, len(names_a)) and bool(sample["action_is_pad"][-1])


def test_bad_inputs_fail_clearly_and_damage_nothing(episodes: Path, tmp_path: Path) -> None:
    with pytest.raises(DataError, match="different tasks"):
        build_dataset("farm", episodes / "mixed", tmp_path / "mixed")
    assert not (tmp_path / "mixed" / "dataset.zarr").exists()
    with pytest.raises(DataError, match="needs force"):
        build_dataset("farm", episodes / "plant", tmp_path / "f", BuildConfig(sync=SyncConfig(force_source="feats")))
    # a corrupted MCAP fails naming the file; the episode on disk is left as it was, no dataset appears
    victim = sorted((episodes / "plant").iterdir())[1] / "episode.mcap"
    good = victim.read_bytes()
    bad = bytearray(good)
    bad[len(good) // 2 : len(good) // 2 + 256] = bytes(256)
    victim.write_bytes(bytes(bad))
    try:
        with pytest.raises(DataError, match=r"episode\.mcap"):
            build_dataset("tactile-aware", episodes / "plant", tmp_path / "c")
        assert victim.read_bytes() == bytes(bad) and not (tmp_path / "c" / "dataset.zarr").exists()
        assert read_meta(victim.parent).status == "complete"
    finally:
        victim.write_bytes(good)
    # an existing dataset is not replaced without overwrite
    build_dataset("vision-only", episodes / "plant", tmp_path / "v")
    before = open_dataset(tmp_path / "v").load(STATE)
    with pytest.raises(DataError, match="already exists"):
        build_dataset("vision-only", episodes / "plant", tmp_path / "v")
    np.testing.assert_array_equal(open_dataset(tmp_path / "v").load(STATE), before)


def test_a_zoomed_build_keeps_the_wrist_frames_centre_and_tells_deployment(episodes: Path, tmp_path: Path) -> None:
    build_dataset("vision-only", episodes / "plant", tmp_path / "z", BuildConfig(camera_zoom=2.0))
    ds = open_dataset(tmp_path / "z")
    images = ds.load(IMAGE)
    assert images.shape[1:] == (96, 96, 3) and ds.attrs["build"]["camera_zoom"] == 2.0
    # the first step's image is the centre half of the frame it was synchronised to, resized
    ep = read_episode(Path(ds.source_episodes[0]["path"]))
    synced = synchronize(ep, SyncConfig(), need_camera=True)
    assert synced.camera_index is not None
    frame = ep.stream(TOPIC_CAMERA).image(int(synced.camera_index[0]))
    h, w = frame.shape[:2]
    np.testing.assert_array_equal(images[0], resize_area(frame[h // 4 : h // 4 + h // 2, w // 4 : w // 4 + w // 2], 96))
    assert not np.array_equal(images[0], resize_area(frame, 96))
    assert demo_context(tmp_path / "z").camera_zoom == 2.0
    with pytest.raises(ConfigurationError, match="camera_zoom"):
        build_dataset("vision-only", episodes / "plant", tmp_path / "bad", BuildConfig(camera_zoom=0.5))
    assert not (tmp_path / "bad").exists()


def test_lerobot_v3_export_layout(episodes: Path, tmp_path: Path) -> None:
    build_dataset("farm", episodes / "plant", tmp_path / "ds", BuildConfig(sync=SyncConfig(subsample=2)))
    ds = open_dataset(tmp_path / "ds")
    out = tmp_path / "lerobot"
    summary = export_lerobot(tmp_path / "ds", out)
    assert summary["fps"] == 12.5
    info = json.loads((out / "meta/info.json").read_text())
    assert info["codebase_version"] == "v3.0"
    assert info["total_episodes"] == 2 and info["total_frames"] == ds.n_steps and info["total_tasks"] == 1
    assert info["splits"] == {"train": "0:2"}
    data_file = out / info["data_path"].format(chunk_index=0, file_index=0)
    assert data_file == out / "data/chunk-000/file-000.parquet"
    for key in ("timestamp", "frame_index", "episode_index", "index", "task_index"):
        assert info["features"][key]["shape"] == [1]
    assert info["features"][STATE]["names"] == list(STATE_NAMES["farm"])
    for key in (IMAGE, FORCE_IMAGE):
        feat = info["features"][key]
        assert feat["dtype"] == "video" and feat["shape"] == [96, 96, 3] and feat["info"]["video.fps"] == 12.5
        video = out / info["video_path"].format(video_key=key, chunk_index=0, file_index=0)
        frames = iio.imread(video)
        assert frames.shape == (ds.n_steps, 96, 96, 3)
        err = np.abs(frames.astype(float) - ds.load(key).astype(float)).mean()
        assert err < 6.0, key
    data = pq.read_table(data_file)
    assert data.num_rows == ds.n_steps
    np.testing.assert_allclose(np.array(data.column(STATE).to_pylist()), ds.load(STATE), rtol=1e-6)
    ep_idx = np.array(data.column("episode_index").to_pylist())
    frame_idx = np.array(data.column("frame_index").to_pylist())
    ts = np.array(data.column("timestamp").to_pylist())
    np.testing.assert_allclose(ts, frame_idx / 12.5, atol=1e-6)
    assert ep_idx.tolist() == [0] * int(ds.episode_ends[0]) + [1] * int(ds.episode_ends[1] - ds.episode_ends[0])
    eps = pq.read_table(out / "meta/episodes/chunk-000/file-000.parquet").to_pydict()
    assert eps["dataset_from_index"] == [0, int(ds.episode_ends[0])]
    assert eps["dataset_to_index"] == ds.episode_ends.tolist()
    assert eps["length"] == np.diff(np.r_[0, ds.episode_ends]).tolist()
    assert eps["tasks"] == [["plant"], ["plant"]]
    assert eps[f"videos/{IMAGE}/from_timestamp"][1] == pytest.approx(ds.episode_ends[0] / 12.5)
    assert f"stats/{STATE}/mean" in eps
    tasks = pq.read_table(out / "meta/tasks.parquet")
    assert tasks.to_pydict() == {"task_index": [0], "task": ["plant"]}
    assert json.loads(tasks.schema.metadata[b"pandas"])["index_columns"] == ["task"]
    stats = json.loads((out / "meta/stats.json").read_text())
    assert np.array(stats[IMAGE]["mean"]).shape == (3, 1, 1)
    np.testing.assert_allclose(stats[STATE]["mean"], ds.stats[STATE].mean)
    with pytest.raises(DataError, match="not empty"):
        export_lerobot(tmp_path / "ds", out)
    # --overwrite replaces an earlier export, and nothing that is not one: never the dataset itself
    other = tmp_path / "notes"
    other.mkdir()
    (other / "keep.txt").write_text("mine")
    with pytest.raises(DataError, match="not a LeRobot export"):
        export_lerobot(tmp_path / "ds", other, ExportConfig(overwrite=True))
    for onto in (tmp_path / "ds", tmp_path / "ds" / "lerobot", tmp_path):
        with pytest.raises(DataError, match="overlaps the dataset"):
            export_lerobot(tmp_path / "ds", onto, ExportConfig(overwrite=True))
    assert (other / "keep.txt").read_text() == "mine" and open_dataset(tmp_path / "ds").n_steps == ds.n_steps
    export_lerobot(tmp_path / "ds", out, ExportConfig(overwrite=True))
    assert json.loads((out / "meta/info.json").read_text()) == info
    assert sorted(p.name for p in tmp_path.iterdir() if p.name.startswith(".")) == []  # no old or tmp left
