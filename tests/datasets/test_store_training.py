"""The dataset store round trip and the training windows with their padding at episode ends."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from farm_core.datasets.schema import ACTION, FORCE_IMAGE, IMAGE, STATE, variant_schema
from farm_core.datasets.store import DatasetWriter, open_dataset, write_dataset
from farm_core.datasets.training import WindowDataset
from farm_core.errors import DataError


def _episode(n: int, offset: float, rng: np.random.Generator) -> dict[str, np.ndarray]:
    """An episode whose vectors encode their global step, so windows can be checked exactly."""
    steps = np.arange(n, dtype=np.float32) + offset
    state = np.repeat(steps[:, None], 11, axis=1) + np.arange(11, dtype=np.float32) / 100
    return {
        IMAGE: rng.integers(0, 256, size=(n, 96, 96, 3), dtype=np.uint8),
        FORCE_IMAGE: rng.integers(0, 256, size=(n, 96, 96, 3), dtype=np.uint8),
        STATE: state,
        ACTION: state + 1000,
    }


@pytest.fixture()
def small_store(tmp_path: Path) -> tuple[Path, list[dict[str, np.ndarray]]]:
    rng = np.random.default_rng(0)
    eps = [_episode(5, 0, rng), _episode(40, 100, rng), _episode(3, 200, rng)]
    schema = variant_schema("farm")
    write_dataset(
        tmp_path / "ds", "farm", schema.features, eps, task="plant", sync={"tol": 0.02}, source_episodes=["a", "b", "c"]
    )
    return tmp_path / "ds", eps


def test_store_round_trip_and_stats(small_store: tuple[Path, list[dict[str, np.ndarray]]]) -> None:
    path, eps = small_store
    ds = open_dataset(path)
    assert ds.variant == "farm" and ds.task == "plant" and ds.sync == {"tol": 0.02}
    assert ds.source_episodes == ["a", "b", "c"]
    assert ds.episode_ends.tolist() == [5, 45, 48]
    all_state = np.concatenate([e[STATE] for e in eps])
    np.testing.assert_array_equal(ds.load(STATE), all_state)
    np.testing.assert_array_equal(ds.episode(1)[IMAGE], eps[1][IMAGE])
    st = ds.stats[STATE]
    np.testing.assert_allclose(st.mean, all_state.astype(np.float64).mean(0), rtol=1e-6)
    np.testing.assert_allclose(st.std, all_state.astype(np.float64).std(0), rtol=1e-5)
    np.testing.assert_allclose(st.min, all_state.min(0))
    img = np.concatenate([e[IMAGE] for e in eps]).reshape(-1, 3) / 255.0
    np.testing.assert_allclose(ds.stats[IMAGE].mean, img.mean(0), rtol=1e-6)
    assert len(ds.stats[IMAGE].mean) == 3


def test_windows_shapes_and_padding(small_store: tuple[Path, list[dict[str, np.ndarray]]]) -> None:
    path, eps = small_store
    wd = WindowDataset(path, obs_horizon=2, action_horizon=32)
    assert len(wd) == 48
    assert set(wd.stats) == {IMAGE, FORCE_IMAGE, STATE, ACTION}
    assert wd.features[STATE].shape == (11,)
    s = wd[0]
    assert s[IMAGE].shape == (2, 3, 96, 96) and s[IMAGE].dtype == torch.float32
    assert float(s[IMAGE].min()) >= 0.0 and float(s[IMAGE].max()) <= 1.0
    assert s[STATE].shape == (2, 11) and s[ACTION].shape == (32, 11)
    assert s["action_is_pad"].shape == (32,) and s["action_is_pad"].dtype == torch.bool
    # first step of episode 0: the observation before the start repeats the first one
    np.testing.assert_array_equal(s[STATE][0].numpy(), eps[0][STATE][0])
    np.testing.assert_array_equal(s[STATE][1].numpy(), eps[0][STATE][0])
    expect_img = torch.from_numpy(eps[0][IMAGE][0]).permute(2, 0, 1).float() / 255
    assert torch.equal(s[IMAGE][0], expect_img) and torch.equal(s[IMAGE][1], expect_img)
    # action window starts one step before t (offset -(To-1)): index 0 padded (before start), then 0..4, then
    # the last action repeated and padded
    pad = s["action_is_pad"].numpy()
    assert pad[0] and not pad[1:6].any() and pad[6:].all()
    np.testing.assert_array_equal(s[ACTION][1:6].numpy(), eps[0][ACTION])
    np.testing.assert_array_equal(s[ACTION][6:].numpy(), np.repeat(eps[0][ACTION][-1:], 26, 0))
    np.testing.assert_array_equal(s[ACTION][0].numpy(), eps[0][ACTION][0])
    # a step in the middle of episode 1 never sees episode 0 or 2
    t = 5 + 8
    m = wd[t]
    np.testing.assert_array_equal(m[STATE].numpy(), eps[1][STATE][7:9])
    np.testing.assert_array_equal(m[ACTION].numpy(), eps[1][ACTION][7:39])
    assert not m["action_is_pad"].any()
    late = wd[5 + 39]
    np.testing.assert_array_equal(late[STATE].numpy(), eps[1][STATE][38:40])
    assert late["action_is_pad"].numpy().tolist() == [False, False] + [True] * 30
    np.testing.assert_array_equal(late[ACTION][2:].numpy(), np.repeat(eps[1][ACTION][-1:], 30, 0))
    # lazy mode serves the same windows
    lazy = WindowDataset(path, in_memory=False)
    for i in (0, 7, 30, 47):
        a, b = wd[i], lazy[i]
        for k in a:
            assert torch.equal(a[k], b[k]), k
    batch = next(iter(torch.utils.data.DataLoader(wd, batch_size=4)))
    assert batch[IMAGE].shape == (4, 2, 3, 96, 96)


def test_writer_refuses_overwrite_and_aborts_cleanly(
    small_store: tuple[Path, list[dict[str, np.ndarray]]], tmp_path: Path
) -> None:
    path, eps = small_store
    schema = variant_schema("farm")
    before = open_dataset(path).load(STATE)
    with pytest.raises(DataError, match="already exists"):
        write_dataset(path, "farm", schema.features, eps, task="plant")
    bad = dict(eps[0])
    del bad[FORCE_IMAGE]
    with (
        pytest.raises(DataError, match="lacks feature"),
        DatasetWriter(path, "farm", schema.features, task="plant", overwrite=True) as w,
    ):
        w.append_episode(eps[1])
        w.append_episode(bad)
    # the failed overwrite left the old store intact and no temporary folder behind
    np.testing.assert_array_equal(open_dataset(path).load(STATE), before)
    assert sorted(p.name for p in path.iterdir()) == ["dataset.zarr"]
    with pytest.raises(DataError, match="no dataset store"):
        open_dataset(tmp_path / "nothing")
