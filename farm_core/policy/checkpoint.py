"""Policy checkpoints: safetensors plus JSON, never pickle.

A checkpoint folder (``OUT/checkpoints/step-NNNNNNN``) holds

- ``config.json``: ``{"format", "policy": PolicyConfig, "train": TrainConfig, "stats": {feature: Stats},
  "step", "variant", "dataset"}``;
- ``model.safetensors``: the inference weights (the EMA when training uses one), normalisation buffers
  included;
- ``training_state.safetensors`` + ``training_state.json``: the online weights, the optimiser moments,
  RNG states, the LR scheduler state and the EMA counter, for resuming.

``OUT/checkpoints/LATEST`` names the newest complete folder; folders are written under a temporary name and
renamed when complete, so a crash never leaves a half checkpoint behind as "latest".
"""

from __future__ import annotations

import json
import os
import shutil
import uuid
from dataclasses import asdict
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import load_file, save_file
from torch import nn

from farm_core.datasets.schema import Stats
from farm_core.errors import DataError
from farm_core.policy.config import PolicyConfig, TrainConfig, policy_config_from_dict, train_config_from_dict
from farm_core.policy.diffusion import DiffusionPolicy

FORMAT = "farm-policy/1"
CONFIG_NAME = "config.json"
MODEL_NAME = "model.safetensors"
STATE_NAME = "training_state.safetensors"
STATE_JSON = "training_state.json"
LATEST = "LATEST"


def _tensors(module: nn.Module) -> dict[str, torch.Tensor]:
    return {k: v.detach().cpu().contiguous() for k, v in module.state_dict().items()}


def write_config(
    folder: Path,
    policy: DiffusionPolicy,
    train: TrainConfig | None,
    step: int,
    extra: dict[str, Any] | None = None,
) -> None:
    doc = {
        "format": FORMAT,
        "variant": policy.config.variant,
        "step": step,
        "policy": policy.config.model_dump(mode="json"),
        "train": train.model_dump(mode="json") if train is not None else None,
        "stats": {k: asdict(v) for k, v in policy.stats.items()},
        **(extra or {}),
    }
    (folder / CONFIG_NAME).write_text(json.dumps(doc, indent=2))


def save_policy(folder: str | Path, policy: DiffusionPolicy, train: TrainConfig | None = None, step: int = 0) -> Path:
    """Write ``config.json`` and ``model.safetensors`` of ``policy`` into ``folder`` (created)."""
    path = Path(folder)
    path.mkdir(parents=True, exist_ok=True)
    save_file(_tensors(policy), str(path / MODEL_NAME), metadata={"format": FORMAT})
    write_config(path, policy, train, step)
    return path


def resolve_checkpoint(path: str | Path) -> Path:
    """A checkpoint folder from a folder that is one, a ``checkpoints`` folder, a training output folder, or
    ``shipped:NAME`` (a policy shipped with the package, :mod:`farm_core.policy.shipped`)."""
    if str(path).startswith("shipped:"):
        from farm_core.policy.shipped import resolve_shipped

        return resolve_shipped(str(path))
    p = Path(path)
    for candidate in (p, p / "checkpoints"):
        if (candidate / CONFIG_NAME).is_file() and (candidate / MODEL_NAME).is_file():
            return candidate
        latest = candidate / LATEST
        if latest.is_file():
            folder = candidate / latest.read_text().strip()
            if (folder / CONFIG_NAME).is_file():
                return folder
    raise DataError(
        f"no policy checkpoint at {p}: pass a folder written by `farm train` (it has {CONFIG_NAME}) or shipped:NAME"
    )


def read_config(folder: str | Path) -> tuple[PolicyConfig, TrainConfig | None, dict[str, Stats], dict[str, Any]]:
    """Validated ``(policy config, train config, stats, whole document)`` of a checkpoint folder."""
    path = resolve_checkpoint(folder)
    try:
        doc = json.loads((path / CONFIG_NAME).read_text())
    except json.JSONDecodeError as err:
        raise DataError(f"{path / CONFIG_NAME} is not valid JSON ({err}): the checkpoint is corrupted") from err
    if doc.get("format") != FORMAT:
        raise DataError(f"{path / CONFIG_NAME} has format {doc.get('format')!r}, expected {FORMAT!r}")
    pcfg = policy_config_from_dict(doc["policy"])
    tcfg = train_config_from_dict(doc["train"]) if doc.get("train") else None
    stats = {k: Stats(**v) for k, v in doc["stats"].items()}
    return pcfg, tcfg, stats, doc


def load_policy(folder: str | Path, device: str | torch.device = "cpu") -> DiffusionPolicy:
    """The policy of a checkpoint folder (or training output folder: its latest checkpoint), in eval mode."""
    path = resolve_checkpoint(folder)
    pcfg, _, stats, _ = read_config(path)
    policy = DiffusionPolicy(pcfg, stats)
    tensors = load_file(str(path / MODEL_NAME))
    missing, unexpected = policy.load_state_dict(tensors, strict=False)
    if missing or unexpected:
        raise DataError(
            f"{path / MODEL_NAME} does not match its config (missing {missing[:3]}, unexpected {unexpected[:3]})"
        )
    return policy.to(device).eval()


def save_training_checkpoint(
    out_dir: str | Path,
    step: int,
    model: DiffusionPolicy,
    inference_model: DiffusionPolicy,
    train: TrainConfig,
    optimizer: torch.optim.Optimizer,
    lr_scheduler: Any,
    ema_step: int,
    rng: dict[str, torch.Tensor],
    extra: dict[str, Any] | None = None,
    keep_last: int = 2,
) -> Path:
    """Write ``OUT/checkpoints/step-NNNNNNN`` atomically and point ``LATEST`` at it; keeps ``keep_last``."""
    root = Path(out_dir) / "checkpoints"
    root.mkdir(parents=True, exist_ok=True)
    name = f"step-{step:07d}"
    tmp = root / f".{name}.tmp-{uuid.uuid4().hex[:6]}"
    tmp.mkdir()
    save_file(_tensors(inference_model), str(tmp / MODEL_NAME), metadata={"format": FORMAT})
    write_config(tmp, inference_model, train, step, extra)
    tensors: dict[str, torch.Tensor] = {f"online.{k}": v for k, v in _tensors(model).items()}
    opt_state = optimizer.state_dict()
    for idx, st in opt_state["state"].items():
        for key, value in st.items():
            if isinstance(value, torch.Tensor):
                tensors[f"optim.{idx}.{key}"] = value.detach().cpu().contiguous()
    for key, value in rng.items():
        tensors[f"rng.{key}"] = value.detach().cpu().contiguous()
    save_file(tensors, str(tmp / STATE_NAME), metadata={"format": FORMAT})
    sched = {k: v for k, v in lr_scheduler.state_dict().items() if k != "lr_lambdas"}
    state_doc = {
        "step": step,
        "ema_step": ema_step,
        "optimizer_param_groups": opt_state["param_groups"],
        "optimizer_state_keys": {str(i): sorted(st) for i, st in opt_state["state"].items()},
        "lr_scheduler": sched,
    }
    (tmp / STATE_JSON).write_text(json.dumps(state_doc, indent=2))
    final = root / name
    if final.exists():
        shutil.rmtree(final)
    os.replace(tmp, final)
    latest_tmp = root / f".{LATEST}.tmp"
    latest_tmp.write_text(name)
    os.replace(latest_tmp, root / LATEST)
    olds = sorted(p for p in root.glob("step-*") if p.is_dir())
    for old in olds[:-keep_last] if keep_last > 0 else []:
        shutil.rmtree(old, ignore_errors=True)
    return final


def latest_training_checkpoint(out_dir: str | Path) -> Path | None:
    """The newest complete training checkpoint under ``OUT/checkpoints``, or None."""
    root = Path(out_dir) / "checkpoints"
    latest = root / LATEST
    if not latest.is_file():
        return None
    folder = root / latest.read_text().strip()
    if not (folder / STATE_NAME).is_file():
        raise DataError(f"{folder} lacks {STATE_NAME}: delete it and {latest}, or train into a new --out")
    return folder


def load_training_state(
    folder: Path,
    model: DiffusionPolicy,
    inference_model: DiffusionPolicy,
    optimizer: torch.optim.Optimizer,
    lr_scheduler: Any,
) -> tuple[int, int, dict[str, torch.Tensor]]:
    """Restore weights, optimiser and scheduler in place; returns ``(step, ema_step, rng states)``."""
    tensors = load_file(str(folder / STATE_NAME))
    doc = json.loads((folder / STATE_JSON).read_text())
    online = {k[len("online.") :]: v for k, v in tensors.items() if k.startswith("online.")}
    model.load_state_dict(online)
    inference_model.load_state_dict(load_file(str(folder / MODEL_NAME)))
    state: dict[int, dict[str, Any]] = {}
    for idx, keys in doc["optimizer_state_keys"].items():
        state[int(idx)] = {k: tensors[f"optim.{idx}.{k}"] for k in keys}
    optimizer.load_state_dict({"state": state, "param_groups": doc["optimizer_param_groups"]})
    sched = lr_scheduler.state_dict()
    sched.update(doc["lr_scheduler"])
    lr_scheduler.load_state_dict(sched)
    rng = {k[len("rng.") :]: v for k, v in tensors.items() if k.startswith("rng.")}
    return int(doc["step"]), int(doc["ema_step"]), rng
