"""The diffusion policy: shapes, normalisation, training on real dataset stores, checkpoints, resume,
the fast inference path, the ``farm train`` command and the policy benchmark (tiny smoke networks)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from farm_core.datasets.schema import ACTION, IMAGE_FEATURES, STATE, VARIANTS, Stats, check_variant, variant_schema
from farm_core.datasets.training import WindowDataset
from farm_core.errors import ConfigurationError, DataError
from farm_core.policy.checkpoint import load_policy, read_config, resolve_checkpoint
from farm_core.policy.config import (
    PolicyConfig,
    TrainConfig,
    policy_config_from_dict,
    policy_config_from_features,
    train_config_for_preset,
)
from farm_core.policy.data import synthetic_episodes, write_synthetic_dataset
from farm_core.policy.diffusion import DiffusionPolicy
from farm_core.policy.fast import FastSampler
from farm_core.policy.normalize import Normalizer
from farm_core.policy.train import Trainer

#: an even smaller network than the smoke preset, for tests that only need the code paths
TINY: dict[str, Any] = {
    "tiny_channels": (8, 16),
    "spatial_softmax_num_keypoints": 4,
    "down_dims": (16, 32, 64),
    "diffusion_step_embed_dim": 16,
}


pytestmark = pytest.mark.usefixtures("one_thread")


def _dataset(tmp_path: Path, variant: str, episodes: int = 2, steps: int = 24, seed: int = 0) -> WindowDataset:
    path = write_synthetic_dataset(tmp_path / f"ds-{variant}", variant, episodes, steps, seed)
    return WindowDataset(path, obs_horizon=2, action_horizon=32)


def _observation(policy: DiffusionPolicy, seed: int = 0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    obs: dict[str, np.ndarray] = {
        n: rng.integers(0, 256, (2, 96, 96, 3), dtype=np.uint8) for n in policy.config.image_features
    }
    obs[STATE] = rng.uniform(-1, 1, (2, policy.config.state_dim)).astype(np.float32)
    return obs


def _noise(cfg: PolicyConfig, seed: int = 7) -> torch.Tensor:
    return torch.randn((1, cfg.horizon, cfg.action_dim), generator=torch.Generator().manual_seed(seed))


def _tiny_policy(variant: str = "farm") -> DiffusionPolicy:
    feats = variant_schema(variant).features
    cfg = policy_config_from_features(variant, feats, "smoke", **TINY)
    stats = {}
    for name, spec in feats.items():
        d = int(spec.shape[-1])
        stats[name] = Stats(min=[-2.0] * d, max=[3.0] * d, mean=[0.4] * d, std=[0.2] * d)
    torch.manual_seed(0)
    return DiffusionPolicy(cfg, stats).eval()


# ------------------------------------------------------------------------------------------------ config
def test_paper_config_matches_the_paper_and_lerobot() -> None:
    cfg = policy_config_from_features("farm", variant_schema("farm").features, "paper")
    assert cfg.image_features == IMAGE_FEATURES["farm"]
    assert (cfg.n_obs_steps, cfg.horizon, cfg.n_action_steps) == (2, 32, 16)
    assert cfg.down_dims == (512, 1024, 2048) and cfg.kernel_size == 5 and cfg.n_groups == 8
    assert cfg.diffusion_step_embed_dim == 128 and cfg.spatial_softmax_num_keypoints == 32
    assert cfg.crop_shape == (84, 84) and cfg.vision_backbone == "resnet18"
    assert (cfg.num_train_timesteps, cfg.num_inference_steps, cfg.inference_scheduler) == (100, 10, "DDIM")
    # (11 state + 2 images x 64 keypoint features) x 2 observation steps
    assert cfg.global_cond_dim == (11 + 2 * 64) * 2
    tcfg = train_config_for_preset("paper")
    assert (tcfg.steps, tcfg.batch_size, tcfg.lr, tcfg.betas, tcfg.weight_decay, tcfg.warmup_steps) == (
        60_000,
        64,
        1e-4,
        (0.95, 0.999),
        1e-6,
        500,
    )


@pytest.mark.parametrize("variant", VARIANTS)
def test_variants_are_configured_from_the_dataset_features(variant: str) -> None:
    schema = variant_schema(variant)
    cfg = policy_config_from_features(variant, schema.features, "smoke")
    assert cfg.image_features == IMAGE_FEATURES[check_variant(variant)]
    assert cfg.state_dim == schema.features[STATE].shape[0]
    assert cfg.action_dim == schema.features[ACTION].shape[0]
    assert cfg.action_names == schema.features[ACTION].names


def test_invalid_configs_are_rejected_with_the_field_named() -> None:
    cfg = policy_config_from_features("farm", variant_schema("farm").features, "smoke")
    d = cfg.model_dump(mode="json")
    assert policy_config_from_dict(json.loads(json.dumps(d))) == cfg
    with pytest.raises(ConfigurationError, match="horizon"):
        policy_config_from_dict({**d, "horizon": 30})
    with pytest.raises(ConfigurationError, match="n_action_steps"):
        policy_config_from_dict({**d, "n_action_steps": 40})
    with pytest.raises(ConfigurationError, match="unknown_field"):
        policy_config_from_dict({**d, "unknown_field": 1})
    with pytest.raises(ConfigurationError, match="preset"):
        policy_config_from_features("farm", variant_schema("farm").features, "huge")
    with pytest.raises(ConfigurationError, match="variant"):
        policy_config_from_features("tactile", variant_schema("farm").features)


# --------------------------------------------------------------------------------- shapes and normalisation
def test_normalisation_round_trip_and_ranges() -> None:
    stats = {
        "img": Stats(min=[0, 0, 0], max=[1, 1, 1], mean=[0.2, 0.5, 0.7], std=[0.1, 0.2, 0.3]),
        STATE: Stats(min=[-3.0, 0.0], max=[1.0, 0.08], mean=[0.0, 0.0], std=[1.0, 1.0]),
    }
    norm = Normalizer(stats, ("img",), (STATE,))
    x = torch.tensor([[-3.0, 0.0], [1.0, 0.08], [-1.0, 0.04]])
    y = norm.normalize(STATE, x)
    assert torch.allclose(y, torch.tensor([[-1.0, -1.0], [1.0, 1.0], [0.0, 0.0]]), atol=1e-6)
    assert torch.allclose(norm.unnormalize(STATE, y), x, atol=1e-6)
    img = torch.rand(4, 2, 3, 8, 8)
    z = norm.normalize("img", img)
    assert torch.allclose(z[:, :, 1], (img[:, :, 1] - 0.5) / 0.2, atol=1e-5)
    assert torch.allclose(norm.unnormalize("img", z), img, atol=1e-6)
    with pytest.raises(DataError, match="lack"):
        Normalizer(stats, ("observation.force_image",), (STATE,))


def test_predict_chunk_and_select_action_shapes() -> None:
    policy = _tiny_policy("farm")
    cfg = policy.config
    obs = _observation(policy)
    chunk = policy.predict_chunk(obs, noise=_noise(cfg))
    assert chunk.shape == (16, cfg.action_dim) and chunk.dtype == np.float32
    # raw units: min-max [-1, 1] clipped samples map into the action statistics' range [-2, 3]
    assert chunk.min() >= -2.0 - 1e-4 and chunk.max() <= 3.0 + 1e-4
    # images given as (2, 3, 96, 96) floats in [0, 1] give the same chunk
    as_float = {n: torch.from_numpy(v).permute(0, 3, 1, 2).float() / 255 for n, v in obs.items() if n != STATE}
    as_float[STATE] = torch.from_numpy(obs[STATE])
    np.testing.assert_allclose(policy.predict_chunk(as_float, noise=_noise(cfg)), chunk, atol=1e-5)

    policy.reset()
    step = {n: v[-1] for n, v in obs.items()}
    first = policy.select_action(step, generator=torch.Generator().manual_seed(0))
    assert first.shape == (cfg.action_dim,)
    assert len(policy._action_queue) == cfg.n_action_steps - 1
    for _ in range(cfg.n_action_steps - 1):
        policy.select_action(step)
    assert len(policy._action_queue) == 0
    policy.select_action(step)  # a new chunk
    assert len(policy._action_queue) == cfg.n_action_steps - 1

    with pytest.raises(DataError, match=r"observation\.force_image"):
        policy.predict_chunk({n: v for n, v in obs.items() if n != "observation.force_image"})
    with pytest.raises(DataError, match="resize"):
        policy.predict_chunk({**obs, "observation.image": np.zeros((2, 64, 64, 3), np.uint8)})
    with pytest.raises(DataError, match="steps"):
        policy.predict_chunk({**obs, STATE: obs[STATE][:1]})


def test_loss_masks_padding_only_when_configured() -> None:
    policy = _tiny_policy("vision-only")
    cfg = policy.config
    g = torch.Generator().manual_seed(0)
    batch: dict[str, torch.Tensor] = {n: torch.rand(3, 2, 3, 96, 96, generator=g) for n in cfg.image_features}
    batch[STATE] = torch.rand(3, 2, cfg.state_dim, generator=g)
    batch[ACTION] = torch.rand(3, cfg.horizon, cfg.action_dim, generator=g)
    batch["action_is_pad"] = torch.zeros(3, cfg.horizon, dtype=torch.bool)
    loss = policy.compute_loss(batch, generator=torch.Generator().manual_seed(1))
    assert loss.ndim == 0 and torch.isfinite(loss)
    with pytest.raises(DataError, match="horizon"):
        policy.compute_loss({**batch, ACTION: batch[ACTION][:, :16]})


# ----------------------------------------------------------------------------------------- fast inference
def test_fast_sampler_matches_the_reference_path() -> None:
    policy = _tiny_policy("tactile-aware")
    obs = _observation(policy, seed=3)
    noise = _noise(policy.config)
    reference = policy.predict_chunk(obs, noise=noise)
    tolerances = {"fp32": 1e-4, "fp16": 2e-2, "bf16": 2e-1}
    for precision, tol in tolerances.items():
        policy.set_fast_inference(FastSampler(policy, precision))  # type: ignore[arg-type]
        fast = policy.predict_chunk(obs, noise=noise)
        assert np.abs(fast - reference).max() < tol, precision
    policy.set_fast_inference(None)
    np.testing.assert_array_equal(policy.predict_chunk(obs, noise=noise), reference)


# ------------------------------------------------------------------------------------------------ training
def test_overfitting_a_small_dataset_lowers_the_loss_tenfold(tmp_path: Path) -> None:
    """Memorise one short synthetic episode. The clean-sample objective (``prediction_type="sample"``,
    a configuration of the same policy) is used because the noise objective's low-noise terms need
    thousands of steps to fall tenfold; the noise objective is trained in the other tests."""
    ds = _dataset(tmp_path, "farm", episodes=1, steps=8)
    pcfg = policy_config_from_features(
        "farm",
        ds.features,
        "smoke",
        prediction_type="sample",
        tiny_channels=(8, 16),
        spatial_softmax_num_keypoints=8,
    )
    tcfg = train_config_for_preset("smoke", steps=70, batch_size=8, lr=3e-3, warmup_steps=10, use_ema=False)
    trainer = Trainer(pcfg, tcfg, ds, tmp_path / "out", device="cpu")
    fixed = next(trainer.batches(1))

    def eval_loss() -> float:
        trainer.policy.eval()
        with torch.no_grad():
            return float(trainer.policy.compute_loss(fixed, generator=torch.Generator().manual_seed(0)))

    def action_error() -> float:
        obs = {n: fixed[n][0] for n in (*pcfg.image_features, STATE)}
        chunk = trainer.policy.predict_chunk(obs, noise=_noise(pcfg))
        return float(np.abs(chunk - fixed[ACTION][0, 1:17].numpy()).mean())

    before, err_before = eval_loss(), action_error()
    result = trainer.run(progress=False)
    after, err_after = eval_loss(), action_error()
    assert result.step == 70
    assert after * 10 <= before, (before, after)
    assert err_after < 0.5 * err_before, (err_before, err_after)
    lines = [json.loads(x) for x in (tmp_path / "out" / "metrics.jsonl").read_text().splitlines()]
    assert lines[-1]["step"] == 70 and lines[-1]["loss"] * 10 < lines[0]["loss"] * 2


@pytest.mark.parametrize("variant", VARIANTS)
def test_every_variant_trains_a_few_smoke_steps(tmp_path: Path, variant: str) -> None:
    ds = _dataset(tmp_path, variant, episodes=2, steps=12, seed=1)
    pcfg = policy_config_from_features(variant, ds.features, "smoke", **TINY)
    tcfg = train_config_for_preset("smoke", steps=3, batch_size=4, log_every=1)
    result = Trainer(pcfg, tcfg, ds, tmp_path / "out", device="cpu").run(progress=False)
    assert result.step == 3 and result.last_loss is not None and np.isfinite(result.last_loss)
    records = [json.loads(x) for x in (tmp_path / "out" / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in records] == [1, 2, 3]
    assert all(np.isfinite(r["loss"]) and r["lr"] > 0 for r in records)
    policy = load_policy(tmp_path / "out")
    assert policy.config.variant == variant
    assert policy.predict_chunk(_observation(policy)).shape == (16, len(variant_schema(variant).features[ACTION].names))


def test_checkpoint_round_trip_gives_identical_actions(tmp_path: Path) -> None:
    ds = _dataset(tmp_path, "farm", episodes=1, steps=10)
    pcfg = policy_config_from_features("farm", ds.features, "smoke", **TINY)
    tcfg = train_config_for_preset("smoke", steps=3, batch_size=4)
    trainer = Trainer(pcfg, tcfg, ds, tmp_path / "out", device="cpu")
    result = trainer.run(progress=False)
    folder = resolve_checkpoint(tmp_path / "out")
    assert folder == result.checkpoint and folder.name == "step-0000003"
    assert {p.name for p in folder.iterdir()} == {
        "config.json",
        "model.safetensors",
        "training_state.safetensors",
        "training_state.json",
    }
    assert not any(p.suffix in (".pt", ".pth", ".pkl", ".bin") for p in (tmp_path / "out").rglob("*"))
    loaded = load_policy(folder)
    pcfg2, tcfg2, stats, doc = read_config(folder)
    assert pcfg2 == pcfg and tcfg2 == tcfg and stats == ds.stats and doc["step"] == 3
    original = trainer.ema_policy.eval()
    obs = _observation(original, seed=5)
    np.testing.assert_array_equal(
        loaded.predict_chunk(obs, noise=_noise(pcfg)), original.predict_chunk(obs, noise=_noise(pcfg))
    )
    np.testing.assert_array_equal(
        loaded.predict_chunk(obs, generator=torch.Generator().manual_seed(3)),
        original.predict_chunk(obs, generator=torch.Generator().manual_seed(3)),
    )
    # the EMA (inference) weights are what model.safetensors holds, and they differ from the online weights
    saved = load_file(str(folder / "model.safetensors"))
    online = dict(trainer.policy.state_dict())
    key = "unet.final_conv.1.weight"
    assert torch.equal(saved[key], trainer.ema_policy.state_dict()[key])
    assert not torch.equal(saved[key], online[key])


def test_resume_continues_the_step_count(tmp_path: Path) -> None:
    ds = _dataset(tmp_path, "force-aware", episodes=1, steps=10)
    pcfg = policy_config_from_features("force-aware", ds.features, "smoke", **TINY)
    out = tmp_path / "out"
    first = Trainer(pcfg, train_config_for_preset("smoke", steps=2, batch_size=4, log_every=1), ds, out, device="cpu")
    first.run(progress=False)
    saved_moments = [first.optimizer.state[p]["exp_avg"].clone() for p in first.policy.parameters()]

    second = Trainer(pcfg, train_config_for_preset("smoke", steps=4, batch_size=4, log_every=1), ds, out, device="cpu")
    assert second.step == 2 and second.resumed_from is not None
    assert second.ema is not None and second.ema.optimization_step == 2
    for p, m in zip(second.policy.parameters(), saved_moments, strict=True):
        assert torch.equal(second.optimizer.state[p]["exp_avg"], m)
    assert second.lr_scheduler.last_epoch == 2
    result = second.run(progress=False)
    assert (result.start_step, result.step) == (2, 4)
    steps = [json.loads(x)["step"] for x in (out / "metrics.jsonl").read_text().splitlines()]
    assert steps == [1, 2, 3, 4]
    assert resolve_checkpoint(out).name == "step-0000004"
    # nothing left to do: a third run resumes at 4 and trains no step
    third = Trainer(pcfg, train_config_for_preset("smoke", steps=4, batch_size=4), ds, out, device="cpu")
    assert third.run(progress=False).step == 4
    # a different network in the same folder is refused
    other = policy_config_from_features("force-aware", ds.features, "smoke")
    with pytest.raises(ConfigurationError, match="different policy configuration"):
        Trainer(other, train_config_for_preset("smoke", steps=5), ds, out, device="cpu")


def test_trainer_rejects_a_dataset_of_another_variant(tmp_path: Path) -> None:
    ds = _dataset(tmp_path, "vision-only", episodes=1, steps=6)
    pcfg = policy_config_from_features("farm", variant_schema("farm").features, "smoke", **TINY)
    with pytest.raises(ConfigurationError, match="variant"):
        Trainer(pcfg, TrainConfig(steps=1), ds, tmp_path / "out", device="cpu")


def test_synthetic_episodes_follow_the_schema() -> None:
    for variant in VARIANTS:
        schema = variant_schema(variant)
        (ep,) = synthetic_episodes(variant, n_episodes=1, steps=5)
        assert set(ep) == set(schema.features)
        for name, spec in schema.features.items():
            assert ep[name].shape == (5, *spec.shape)
        # action at t is the state at t+1 (components in action order)
        names = schema.features[ACTION].names
        s_names = schema.features[STATE].names
        common = [n for n in names if n in s_names]
        for n in common:
            np.testing.assert_allclose(ep[ACTION][:-1, names.index(n)], ep[STATE][1:, s_names.index(n)])


# --------------------------------------------------------------------------------------------- command line
def test_farm_train_command_trains_and_resumes(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from app.cli.main import main

    ds_path = write_synthetic_dataset(tmp_path / "ds", "vision-only", 1, 8)
    out = tmp_path / "run"
    common = ["train", "--variant", "vision-only", "--dataset", str(ds_path), "--out", str(out), "--no-progress"]
    assert main([*common, "--steps", "2", "--batch-size", "2", "--json"]) == 0
    first = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert first["step"] == 2 and first["resumed_from"] is None and first["preset"] == "smoke"
    assert main([*common, "--steps", "3", "--batch-size", "2", "--json"]) == 0
    second = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert second["start_step"] == 2 and second["step"] == 3 and second["resumed_from"].endswith("step-0000002")
    assert main(["train", "--variant", "farm", "--dataset", str(ds_path), "--out", str(out), "--steps", "1"]) == 2
    assert "vision-only" in capsys.readouterr().err
    # starting over there moves the earlier run aside: its checkpoints and metrics are kept, byte for byte
    earlier = {p.relative_to(out): p.read_bytes() for p in out.rglob("*") if p.is_file()}
    assert main([*common, "--steps", "1", "--batch-size", "2", "--no-resume", "--json"]) == 0
    third = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    moved = Path(third["earlier_run_moved_to"])
    assert third["resumed_from"] is None and third["step"] == 1 and moved.parent == out / "previous-runs"
    assert {p.relative_to(moved): p.read_bytes() for p in moved.rglob("*") if p.is_file()} == earlier


def test_policy_benchmark_reports_every_key() -> None:
    from app.bench import policy as bench

    parser = argparse.ArgumentParser()
    bench.add_arguments(parser)
    args = parser.parse_args(
        ["--preset", "smoke", "--train-batches", "2", "--chunk-repeats", "1", "--train-repeats", "1", "--threads", "1"]
    )
    result = bench.run(args)
    for key in ("chunk_ms", "chunk_ms_reference", "chunk_max_abs_diff", "train_step_s_b2", "params", "modes"):
        assert key in result, key
    assert set(result["modes"]) == {"fp32", "fp16", "int8"}
    assert result["modes"]["fp32"]["max_abs_diff"] < 1e-3
    assert result["chunk_ms"] > 0 and result["params"] > 0
