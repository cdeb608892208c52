"""The CPU preset's parts: the normalisation floor, the held-out split, the held-out chunk error and its
place in the training metrics (on real dataset stores; tiny networks, a few steps)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from farm_core.datasets.schema import ACTION, STATE, Stats
from farm_core.datasets.training import WindowDataset, split_windows
from farm_core.errors import ConfigurationError
from farm_core.policy.config import PRESETS, policy_config_from_features, train_config_for_preset
from farm_core.policy.data import write_synthetic_dataset
from farm_core.policy.diffusion import DiffusionPolicy
from farm_core.policy.normalize import Normalizer, widened_range
from farm_core.policy.relative import policy_stats
from farm_core.policy.train import Trainer
from farm_core.policy.validation import chunk_error, evenly_spaced

pytestmark = pytest.mark.usefixtures("one_thread")


def test_a_component_constant_up_to_float_noise_normalises_near_zero_and_wide_ones_keep_min_max() -> None:
    # a top-down gripper's rotation entry spans 1e-6; the position spans 4 cm
    stats = {
        STATE: Stats(min=[0.43, 0.999999], max=[0.47, 1.0], mean=[0.45, 1.0], std=[0.01, 1e-7]),
        ACTION: Stats(min=[0.43], max=[0.47], mean=[0.45], std=[0.01]),
    }
    plain = Normalizer(stats, (), (STATE, ACTION))
    floored = Normalizer(stats, (), (STATE, ACTION), min_range=0.02)
    x = torch.tensor([[0.47, 0.999999]])
    assert plain.normalize(STATE, x)[0, 1].item() == pytest.approx(-1.0, abs=1e-3)  # noise spread over [-1, 1]
    assert floored.normalize(STATE, x)[0, 1].item() == pytest.approx(0.0, abs=1e-3)
    assert floored.normalize(STATE, x)[0, 0].item() == pytest.approx(plain.normalize(STATE, x)[0, 0].item())
    back = floored.unnormalize(STATE, floored.normalize(STATE, x))
    assert torch.allclose(back, x, atol=1e-6)
    lo, hi = widened_range(torch.tensor([1.0]), torch.tensor([1.0]), 0.5)
    assert (lo.item(), hi.item()) == (0.75, 1.25)


def test_a_negative_normalisation_floor_is_refused() -> None:
    from farm_core.datasets.schema import variant_schema

    with pytest.raises(ConfigurationError, match="norm_min_range"):
        policy_config_from_features("farm", variant_schema("farm").features, "cpu", norm_min_range=-1.0)


def test_the_held_out_split_keeps_the_last_episodes_apart_and_small_datasets_whole(tmp_path: Path) -> None:
    path = write_synthetic_dataset(tmp_path / "ds", "farm", n_episodes=4, steps=20)
    train, val = split_windows(path, 2, 32, val_episodes=1)
    assert val is not None
    assert (len(train), len(val)) == (60, 20)
    # the held-out windows are exactly the last episode's, in order
    last = WindowDataset(path, 2, 32, episodes=[3])
    assert torch.equal(val[0][ACTION], last[0][ACTION]) and torch.equal(val[19][STATE], last[19][STATE])
    whole, none = split_windows(path, 2, 32, val_episodes=4)
    assert none is None and len(whole) == 80
    with pytest.raises(ConfigurationError, match="not in the dataset"):
        WindowDataset(path, 2, 32, episodes=[7])


def test_evenly_spaced_indices_cover_the_range() -> None:
    assert evenly_spaced(10, 4) == [0, 3, 6, 9]
    assert evenly_spaced(3, 10) == [0, 1, 2]
    assert evenly_spaced(0, 5) == []


def test_chunk_error_is_repeatable_and_in_centimetres(tmp_path: Path) -> None:
    path = write_synthetic_dataset(tmp_path / "ds", "force-aware", n_episodes=2, steps=24)
    ds = WindowDataset(path, 2, 32)
    pcfg = policy_config_from_features("force-aware", ds.features, "smoke", num_inference_steps=2)
    policy = DiffusionPolicy(pcfg, ds.stats)
    a = chunk_error(policy, ds, n_samples=8)
    b = chunk_error(policy, ds, n_samples=8)
    assert a == b and a.n_windows == 8
    # an untrained policy samples about uniformly over the normalised range: errors of centimetres
    span_cm = 100 * float(np.linalg.norm(np.subtract(ds.stats[ACTION].max[:3], ds.stats[ACTION].min[:3])))
    assert 0.1 < a.mean_cm < span_cm and a.first_step_cm > 0 and a.p95_cm >= a.mean_cm
    assert policy.training  # the mode it had before the measurement


def test_training_with_held_out_episodes_logs_the_chunk_error(tmp_path: Path) -> None:
    assert "cpu" in PRESETS
    path = write_synthetic_dataset(tmp_path / "ds", "farm", n_episodes=3, steps=20)
    train, val = split_windows(path, 2, 32, val_episodes=1)
    pcfg = policy_config_from_features(
        "farm", train.features, "cpu", tiny_channels=(8, 16), down_dims=(16, 32, 64), num_inference_steps=2
    )
    tcfg = train_config_for_preset("cpu", steps=4, batch_size=4, log_every=2, val_every=2, warmup_steps=1)
    result = Trainer(pcfg, tcfg, train, tmp_path / "out", device="cpu", val_dataset=val).run(progress=False)
    assert result.step == 4
    records = [json.loads(x) for x in (tmp_path / "out" / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in records] == [2, 4]
    assert all(r["val_chunk_mean_cm"] > 0 and r["val_chunk_n_windows"] == 20 for r in records)


def test_a_gathered_batch_equals_the_collated_items(tmp_path: Path) -> None:
    from torch.utils.data import default_collate

    from farm_core.policy.data import BatchedWindowSource

    path = write_synthetic_dataset(tmp_path / "ds", "tactile-aware", n_episodes=3, steps=20)
    for ds in (WindowDataset(path, 2, 32), WindowDataset(path, 2, 32, episodes=[2, 0], in_memory=False)):
        assert isinstance(ds, BatchedWindowSource)
        indices = [0, 5, 19, 20, len(ds) - 1, -1, 7]
        batch = ds.get_batch(indices)
        expected = default_collate([ds[i] for i in indices])
        assert batch.keys() == expected.keys()
        for key, value in expected.items():
            assert batch[key].dtype == value.dtype and torch.equal(batch[key], value), key
        with pytest.raises(IndexError):
            ds.get_batch([len(ds)])


def test_k_noise_draws_per_window_equal_the_loss_of_the_window_repeated_k_times(tmp_path: Path) -> None:
    from farm_core.policy.train import draw_step, step_generator

    path = write_synthetic_dataset(tmp_path / "ds", "farm", n_episodes=2, steps=20)
    ds = WindowDataset(path, 2, 32)
    pcfg = policy_config_from_features("farm", ds.features, "cpu", tiny_channels=(8, 16), down_dims=(16, 32, 64))
    policy = DiffusionPolicy(pcfg, policy_stats(pcfg, ds)).eval()
    batch = ds.get_batch([0, 7, 30])
    draws = draw_step(pcfg, step_generator(0, 5), 3, slice(0, 3), None, noise_draws=4)
    assert draws.noise.shape == (12, 32, pcfg.action_dim) and draws.timesteps.shape == (12,)
    once = policy.loss_with_draws(batch, draws.noise, draws.timesteps)
    repeated = {k: v.repeat_interleave(4, dim=0) for k, v in batch.items()}
    assert torch.allclose(once, policy.loss_with_draws(repeated, draws.noise, draws.timesteps), atol=1e-6)
    # one draw per window is the plain step's randomness
    single = draw_step(pcfg, step_generator(0, 5), 3, slice(0, 3), None)
    assert single.noise.shape == (3, 32, pcfg.action_dim)


def test_farm_train_sets_policy_fields_and_holds_episodes_out(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from app.cli.main import main

    ds_path = write_synthetic_dataset(tmp_path / "ds", "force-aware", 3, 12)
    out = tmp_path / "run"
    argv = ["train", "--variant", "force-aware", "--dataset", str(ds_path), "--out", str(out), "--no-progress"]
    small = ["--set", "tiny_channels=[8,16]", "--set", "down_dims=[16,32,64]", "--set", "num_inference_steps=2"]
    assert (
        main(
            [
                *argv,
                "--preset",
                "cpu",
                *small,
                "--steps",
                "2",
                "--batch-size",
                "2",
                "--val-episodes",
                "1",
                "--log-every",
                "1",
                "--json",
            ]
        )
        == 0
    )
    result = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert result["preset"] == "cpu" and result["step"] == 2
    cfg = json.loads((out / "checkpoints" / "step-0000002" / "config.json").read_text())
    assert cfg["policy"]["down_dims"] == [16, 32, 64] and cfg["policy"]["prediction_type"] == "sample"
    records = [json.loads(x) for x in (out / "metrics.jsonl").read_text().splitlines()]
    assert records[-1]["val_chunk_n_windows"] == 12  # the third episode's windows
    # a field the configuration does not have is refused before anything is written
    bad = tmp_path / "bad"
    argv_bad = ["train", "--variant", "force-aware", "--dataset", str(ds_path), "--out", str(bad)]
    assert main([*argv_bad, "--set", "no_such_field=1"]) == 2
    assert "no_such_field" in capsys.readouterr().err and not bad.exists()


def test_position_noise_moves_only_the_observed_tcp_position(tmp_path: Path) -> None:
    from farm_core.policy.train import add_position_noise, draw_step, step_generator

    path = write_synthetic_dataset(tmp_path / "ds", "farm", n_episodes=1, steps=20)
    ds = WindowDataset(path, 2, 32)
    pcfg = policy_config_from_features("farm", ds.features, "cpu", state_position_noise_m=0.005)
    draws = draw_step(pcfg, step_generator(0, 3), 4, slice(0, 4), None)
    assert draws.state_noise is not None and draws.state_noise.shape == (4, 2, 3)
    assert 0.001 < float(draws.state_noise.std()) < 0.02
    state = ds.get_batch([0, 1, 2, 3])[STATE]
    noisy = add_position_noise(pcfg, state, draws.state_noise)
    moved = [i for i in range(state.shape[-1]) if not torch.equal(noisy[..., i], state[..., i])]
    assert [pcfg.state_names[i] for i in moved] == ["x", "y", "z"]
    # without the option nothing is drawn, and the step's other draws are unchanged
    plain = draw_step(
        policy_config_from_features("farm", ds.features, "cpu"), step_generator(0, 3), 4, slice(0, 4), None
    )
    assert plain.state_noise is None and torch.equal(plain.noise, draws.noise)
    with pytest.raises(ConfigurationError, match="state_position_noise_m"):
        policy_config_from_features("farm", ds.features, "cpu", state_position_noise_m=-0.1)
