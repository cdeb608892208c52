"""The FARM diffusion policy and its baselines (one code path, configured from the dataset's features).

Typical use::

    from farm_core.policy import load_policy, FastSampler
    policy = load_policy("runs/farm")           # a `farm train --out` folder or a checkpoint folder
    policy.set_fast_inference(FastSampler(policy, "fp16"))   # optional: the fast CPU/GPU path
    actions = policy.predict_chunk(obs)         # obs: {feature: (2, ...)}; -> (16, action_dim)

Modules: :mod:`.config` (validated configs, presets), :mod:`.diffusion` (the policy), :mod:`.unet`,
:mod:`.vision`, :mod:`.normalize`, :mod:`.fast` (optimised inference), :mod:`.train` (training loop),
:mod:`.checkpoint` (safetensors + JSON), :mod:`.ema`, :mod:`.data` (dataset interface, synthetic data).
"""

from farm_core.policy.checkpoint import load_policy, resolve_checkpoint, save_policy
from farm_core.policy.config import (
    PolicyConfig,
    TrainConfig,
    policy_config_from_features,
    train_config_for_preset,
)
from farm_core.policy.diffusion import DiffusionPolicy
from farm_core.policy.fast import FastSampler

__all__ = [
    "DiffusionPolicy",
    "FastSampler",
    "PolicyConfig",
    "TrainConfig",
    "load_policy",
    "policy_config_from_features",
    "resolve_checkpoint",
    "save_policy",
    "train_config_for_preset",
]
