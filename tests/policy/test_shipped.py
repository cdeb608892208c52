"""Shipped policies: a real (tiny, two-step) trained checkpoint shipped into a folder, loaded through
``shipped:NAME`` (library, ``farm eval``), the refusals, and the policies that really ship with the package."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

import farm_core.policy.shipped as shipped_module
import farm_core.policy.train  # noqa: F401  (before any MuJoCo render: see preload_policy_stack)
from farm_core.datasets.schema import ACTION, STATE
from farm_core.datasets.training import WindowDataset
from farm_core.errors import ConfigurationError, DataError
from farm_core.eval.checkpoints import checkpoint_info
from farm_core.eval.demos import demo_context
from farm_core.policy.checkpoint import load_policy, read_config, resolve_checkpoint
from farm_core.policy.config import policy_config_from_features, train_config_for_preset
from farm_core.policy.data import write_synthetic_dataset
from farm_core.policy.diffusion import DiffusionPolicy
from farm_core.policy.shipped import (
    EXPECTED_NAMES,
    MAX_BYTES,
    SHIPPED_DIR,
    get_shipped,
    list_shipped,
    resolve_shipped,
    ship_checkpoint,
)
from farm_core.policy.train import Trainer

#: a network smaller than the smoke preset's (the code paths only)
TINY: dict[str, Any] = {
    "tiny_channels": (8, 16),
    "spatial_softmax_num_keypoints": 4,
    "down_dims": (16, 32, 64),
    "diffusion_step_embed_dim": 16,
}


def train_tiny_checkpoint(root: Path, variant: str = "farm") -> Path:
    """A real checkpoint: two training steps of a tiny network on a synthetic dataset store; returns the
    ``farm train`` output folder (its config names the dataset, ``ROOT/ds``)."""
    torch.set_num_threads(1)
    ds_path = write_synthetic_dataset(root / "ds", variant, n_episodes=2, steps=24)
    ds = WindowDataset(ds_path, obs_horizon=2, action_horizon=32)
    pcfg = policy_config_from_features(variant, ds.features, "smoke", **TINY)
    tcfg = train_config_for_preset("smoke", steps=2, batch_size=4, save_every=2, log_every=1, warmup_steps=1)
    Trainer(pcfg, tcfg, ds, root / "train", device="cpu", dataset_path=str(ds_path.resolve())).run(progress=False)
    return root / "train"


@pytest.fixture(scope="module")
def trained(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return train_tiny_checkpoint(tmp_path_factory.mktemp("shipped-train"))


pytestmark = pytest.mark.usefixtures("one_thread")


def observation(policy: DiffusionPolicy, seed: int = 0) -> dict[str, np.ndarray]:
    """A random observation window of the policy's own shapes."""
    cfg = policy.config
    _, h, w = cfg.image_shape
    rng = np.random.default_rng(seed)
    obs: dict[str, np.ndarray] = {
        n: rng.integers(0, 256, (cfg.n_obs_steps, h, w, 3), dtype=np.uint8) for n in cfg.image_features
    }
    obs[STATE] = rng.uniform(-1, 1, (cfg.n_obs_steps, cfg.state_dim)).astype(np.float32)
    return obs


def test_ship_copies_only_the_inference_files_and_loads_through_shipped_name(
    trained: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    root = tmp_path / "shipped"
    record = {"command": "farm reproduce --profile cpu", "steps": 2, "held_out_chunk_error_cm": 1.5}
    folder = ship_checkpoint(trained, "farm-synthetic", root=root, record=record)
    assert folder == root / "farm-synthetic"
    assert sorted(p.name for p in root.iterdir()) == ["farm-synthetic"]  # no temporary folder left behind
    assert sorted(p.name for p in folder.iterdir()) == ["config.json", "model.safetensors", "training.json"]
    src = resolve_checkpoint(trained)
    assert (folder / "model.safetensors").read_bytes() == (src / "model.safetensors").read_bytes()
    assert json.loads((folder / "training.json").read_text()) == record
    doc = json.loads((folder / "config.json").read_text())
    original = json.loads((src / "config.json").read_text())
    assert {k: doc[k] for k in original} == original  # the checkpoint's config, unchanged
    facts = doc["demonstrations"]
    assert facts["task"] == "synthetic" and facts["force_source"] == "gt" and facts["width_source"] == "aruco"
    assert facts["dt_s"] == pytest.approx(0.04) and len(facts["camera_size"]) == 2 and facts["n_demos"] == 2
    assert doc["shipped"]["name"] == "farm-synthetic" and doc["shipped"]["task"] == "synthetic"

    (p,) = list_shipped(root)
    assert (p.name, p.ref, p.variant, p.task, p.step) == (
        "farm-synthetic",
        "shipped:farm-synthetic",
        "farm",
        "synthetic",
        2,
    )
    assert p.title == "FARM synthetic (shipped)" and p.training == record
    assert p.size_bytes == sum(f.stat().st_size for f in folder.iterdir()) <= MAX_BYTES
    assert resolve_shipped("shipped:farm-synthetic", root) == folder == get_shipped("farm-synthetic", root).path

    # ``shipped:NAME`` wherever a checkpoint path goes (the package folder by default: pointed at ROOT here)
    monkeypatch.setattr(shipped_module, "SHIPPED_DIR", root)
    assert resolve_checkpoint("shipped:farm-synthetic") == folder
    assert resolve_checkpoint(Path("shipped:farm-synthetic")) == folder  # as argparse's type=Path gives it
    pcfg, _, _, _ = read_config("shipped:farm-synthetic")
    policy = load_policy(Path("shipped:farm-synthetic"))
    reference = load_policy(src)
    obs = observation(policy)
    noise = torch.randn((1, pcfg.horizon, pcfg.action_dim), generator=torch.Generator().manual_seed(3))
    chunk = policy.predict_chunk(obs, noise=noise)
    assert chunk.shape == (pcfg.n_action_steps, pcfg.action_dim)
    np.testing.assert_array_equal(chunk, reference.predict_chunk(obs, noise=noise))
    info = checkpoint_info("shipped:farm-synthetic")
    assert info.path == folder and info.variant == "farm" and info.demonstrations == facts

    # shipping again replaces the policy in place (one folder, the new record)
    ship_checkpoint(trained, "farm-synthetic", root=root, record={"steps": 2, "again": True})
    assert sorted(p.name for p in root.iterdir()) == ["farm-synthetic"]
    assert get_shipped("farm-synthetic", root).training == {"steps": 2, "again": True}


def test_demo_context_falls_back_to_the_recorded_facts_when_the_dataset_is_missing(tmp_path: Path) -> None:
    recorded = {
        "task": "screw",
        "dt_s": 0.08,
        "force_source": "feats",
        "width_source": "gripper",
        "gripper_closed_below_m": 0.02,
        "camera_size": [212, 120],
        "force_estimator": {"weights_blake2b": "abc"},
    }
    ctx = demo_context(tmp_path / "gone", recorded)
    assert ctx.forces == [] and "not on this machine" in (ctx.reason or "")
    assert (ctx.task, ctx.dt_s, ctx.force_source, ctx.width_source) == ("screw", 0.08, "feats", "gripper")
    assert ctx.gripper_closed_below_m == 0.02 and ctx.camera_size == (212, 120)
    assert ctx.force_estimator == {"weights_blake2b": "abc"}
    # without recorded facts: the defaults, as before
    plain = demo_context(tmp_path / "gone")
    assert plain.camera_size != (212, 120) and "does not exist" in (plain.reason or "")


def test_refusals_bad_name_too_large_unknown_name_and_no_dataset(trained: Path, tmp_path: Path) -> None:
    root = tmp_path / "shipped"
    for bad in ("Farm-Grape", "farm_grape", "../x", "farm grape", "", "-farm", "farm/grape"):
        with pytest.raises(ConfigurationError, match="not valid"):
            ship_checkpoint(trained, bad, root=root)
    assert not root.exists()

    big = tmp_path / "big"
    shutil.copytree(resolve_checkpoint(trained), big)
    with open(big / "model.safetensors", "r+b") as f:  # a sparse file: over the limit without writing 20 MB
        f.truncate(MAX_BYTES + 1)
    with pytest.raises(ConfigurationError, match=r"at most 21\.0 MB"):
        ship_checkpoint(big, "farm-big", root=root)
    assert not (root / "farm-big").exists()

    ship_checkpoint(trained, "farm-one", root=root)
    with pytest.raises(DataError, match=r"no shipped policy 'farm-two' \(shipped: shipped:farm-one\)"):
        resolve_shipped("shipped:farm-two", root)
    with pytest.raises(DataError, match="holds no policy yet"):
        resolve_shipped("shipped:farm-two", tmp_path / "empty")
    with pytest.raises(ConfigurationError, match="not valid"):
        resolve_shipped("shipped:../farm-one", root)
    with pytest.raises(ConfigurationError, match="shipped already"):
        ship_checkpoint("shipped:farm-one", "farm-copy", root=root)

    # a checkpoint whose dataset is gone and that recorded nothing cannot ship (its observation is unknown)
    lost = tmp_path / "lost"
    shutil.copytree(resolve_checkpoint(trained), lost)
    doc = json.loads((lost / "config.json").read_text())
    doc["dataset"] = str(tmp_path / "no-such-dataset")
    (lost / "config.json").write_text(json.dumps(doc))
    with pytest.raises(ConfigurationError, match="is not here"):
        ship_checkpoint(lost, "farm-lost", root=root)
    assert [p.name for p in list_shipped(root)] == ["farm-one"]


def test_farm_eval_runs_a_shipped_policy_without_its_dataset(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    """``farm eval --checkpoint shipped:NAME`` on a machine without the training dataset: the rollout runs
    with the observation the shipped config recorded, W1 is null with its reason."""
    from app.cli.main import main

    train_root = tmp_path / "machine-a"
    root = tmp_path / "shipped"
    ship_checkpoint(train_tiny_checkpoint(train_root), "farm-synthetic", root=root)
    shutil.rmtree(train_root)  # another machine: neither the dataset nor the training folder is there
    cfg_path = root / "farm-synthetic" / "config.json"
    doc = json.loads(cfg_path.read_text())
    doc["demonstrations"].update(camera_size=[212, 120], width_source="gripper")  # not the defaults
    cfg_path.write_text(json.dumps(doc))
    monkeypatch.setattr(shipped_module, "SHIPPED_DIR", root)
    out = tmp_path / "eval"
    args = ["eval", "--checkpoint", "shipped:farm-synthetic", "--task", "grape", "--rollouts", "1"]
    rc = main([*args, "--max-seconds", "0.3", "--device", "cpu", "--out", str(out), "--no-plots", "--json"])
    assert rc == 0
    result = json.loads(capsys.readouterr().out)
    assert result["n"] == 1 and len(result["outcomes"]) == 1
    assert result["w1_n"] is None and "not on this machine" in result["w1_reason"]
    saved = json.loads((out / "evaluation.json").read_text())
    assert saved["checkpoint"] == str(root / "farm-synthetic")
    assert saved["observation"]["camera_size"] == [212, 120] and saved["observation"]["width_source"] == "gripper"

    rc = main(["eval", "--checkpoint", "shipped:farm-nothing", "--task", "grape", "--rollouts", "1"])
    assert rc == 2
    err = capsys.readouterr().err
    assert "no shipped policy 'farm-nothing'" in err and "shipped:farm-synthetic" in err


_REAL = list_shipped()
_REAL_NAMES = {p.name for p in _REAL}


@pytest.mark.parametrize(
    "name",
    [
        pytest.param(
            n,
            marks=pytest.mark.xfail(
                n not in _REAL_NAMES,
                strict=True,
                reason=f"{n} does not ship yet: farm reproduce --profile cpu --ship adds it (issue 26, 4)",
            ),
        )
        for n in EXPECTED_NAMES
    ],
)
def test_every_shipped_policy_loads_and_predicts_a_chunk(name: str) -> None:
    """The policies in the package itself: each expected one is there, within the size limit, knows its
    task, and predicts a chunk of its configured shape."""
    found = {p.name: p for p in _REAL}
    assert name in found, f"{SHIPPED_DIR} lacks {name} (it has {sorted(found) or 'none'})"
    p = found[name]
    assert p.size_bytes <= MAX_BYTES
    assert p.variant == "farm" and p.task == name.removeprefix("farm-")
    info = checkpoint_info(p.ref)
    assert info.demonstrations is not None and info.demonstrations.get("camera_size")
    policy = load_policy(p.ref)
    cfg = policy.config
    chunk = policy.predict_chunk(observation(policy), generator=torch.Generator().manual_seed(0))
    assert chunk.shape == (cfg.n_action_steps, cfg.action_dim) and np.isfinite(chunk).all()
    assert cfg.action_dim == len(policy.stats[ACTION].min)
    assert os.access(p.path / "config.json", os.R_OK)
