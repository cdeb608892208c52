"""Typed, validated configuration of the FARM diffusion policy and of its training.

The policy configuration follows LeRobot's ``DiffusionConfig`` at the paper's settings (Chi et al.'s
diffusion policy): a 1D temporal conv U-Net with FiLM conditioning, one ResNet-18 per image input, DDPM
training and DDIM inference. The variant-specific parts (which image inputs, the state and action sizes and
their component names) come from the dataset's features (:mod:`farm_core.datasets.schema` or the store
attrs), never from per-variant code.

Three presets exist: ``paper`` (the paper's network, 60,000 steps at batch 64), ``cpu`` (trains in under
45 minutes on two CPU cores: a small encoder and U-Net, x0 prediction, relative action chunks, no random
crop, state and action components normalised over at least ``norm_min_range``; ``docs/policies.md`` has
the ablation that chose it) and ``smoke`` (a tiny network that trains in CI minutes on a CPU and proves the
plumbing only).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, ValidationError, model_validator

from farm_core.datasets.schema import ACTION, STATE, FeatureSpec, Variant, check_variant, variant_schema
from farm_core.errors import ConfigurationError

Preset = Literal["smoke", "cpu", "paper"]
PRESETS: tuple[Preset, ...] = ("smoke", "cpu", "paper")


class _Frozen(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class PolicyConfig(_Frozen):
    """The network and diffusion process. Shapes: images ``image_shape`` = (C, H, W) as the policy sees them."""

    variant: Variant
    image_features: tuple[str, ...]
    image_shape: tuple[int, int, int] = (3, 96, 96)
    state_dim: int
    action_dim: int
    state_names: tuple[str, ...] = ()
    action_names: tuple[str, ...] = ()
    # horizons (steps of the synchronised dataset clock)
    n_obs_steps: int = 2
    horizon: int = 32
    n_action_steps: int = 16
    # vision
    vision_backbone: Literal["resnet18", "tiny"] = "resnet18"
    tiny_channels: tuple[int, ...] = (16, 32, 32)
    #: stride of each tiny-backbone convolution (1 or 2; one per channel entry; empty: 2 for every layer):
    #: a stride of 1 in the last layer gives the spatial softmax a feature map twice as fine, for objects a
    #: few pixels across
    tiny_strides: tuple[int, ...] = ()
    crop_shape: tuple[int, int] = (84, 84)
    crop_is_random: bool = True
    use_group_norm: bool = True
    spatial_softmax_num_keypoints: int = 32
    # U-Net
    down_dims: tuple[int, ...] = (512, 1024, 2048)
    kernel_size: int = 5
    n_groups: int = 8
    diffusion_step_embed_dim: int = 128
    use_film_scale_modulation: bool = True
    # diffusion
    num_train_timesteps: int = 100
    beta_schedule: Literal["squaredcos_cap_v2", "linear", "scaled_linear"] = "squaredcos_cap_v2"
    beta_start: float = 0.0001
    beta_end: float = 0.02
    prediction_type: Literal["epsilon", "sample"] = "epsilon"
    clip_sample: bool = True
    clip_sample_range: float = 1.0
    inference_scheduler: Literal["DDIM", "DDPM"] = "DDIM"
    num_inference_steps: int = 10
    do_mask_loss_for_padding: bool = False
    #: smallest range (raw units) a state or action component is normalised over (0: plain min-max)
    norm_min_range: float = 0.0
    #: standard deviation (m) of Gaussian noise on the observed TCP position in training (0: none), so that
    #: the policy cannot fit the demonstrations by continuing its own pose (farm_core.policy.train)
    state_position_noise_m: float = 0.0
    #: denoise the action's x, y, z as offsets from the current TCP position (UMI's relative trajectory,
    #: farm_core.policy.relative); inputs and outputs stay absolute
    relative_position_actions: bool = False
    #: condition on the observed x, y, z relative to the current one (the past steps' motion) instead of the
    #: absolute position: where to go must then come from the images (farm_core.policy.relative)
    relative_position_state: bool = False
    #: probability that a training window's observed x, y, z are hidden from the policy (set to the middle
    #: of their normalised range), so that where to go has to come from the images too (0: never)
    position_state_dropout: float = 0.0
    #: standard deviation of the sampler's starting noise at inference (1: DDIM from a standard normal as
    #: trained; 0: from its mean, so that one observation always gives one chunk and consecutive chunks do
    #: not jump between samples of a broad distribution; the noise of training is unchanged)
    inference_noise_scale: float = 1.0

    @model_validator(mode="after")
    def _check(self) -> PolicyConfig:
        if self.n_obs_steps < 1:
            raise ValueError("n_obs_steps must be >= 1")
        if self.n_action_steps < 1 or self.n_obs_steps - 1 + self.n_action_steps > self.horizon:
            raise ValueError(
                f"n_action_steps ({self.n_action_steps}) must fit in horizon ({self.horizon}) after the "
                f"n_obs_steps-1 ({self.n_obs_steps - 1}) past steps"
            )
        factor = 2 ** (len(self.down_dims) - 1)
        if self.horizon % factor:
            raise ValueError(f"horizon ({self.horizon}) must be a multiple of {factor} (2^(len(down_dims)-1))")
        if any(d % self.n_groups for d in self.down_dims):
            raise ValueError(f"every down dim {self.down_dims} must be divisible by n_groups ({self.n_groups})")
        if not 0.0 <= self.position_state_dropout < 1.0:
            raise ValueError("position_state_dropout must be in [0, 1)")
        if not 0.0 <= self.inference_noise_scale <= 1.0:
            raise ValueError("inference_noise_scale must be in [0, 1]")
        if self.kernel_size % 2 != 1:
            raise ValueError("kernel_size must be odd")
        if self.tiny_strides and (
            len(self.tiny_strides) != len(self.tiny_channels) or any(t not in (1, 2) for t in self.tiny_strides)
        ):
            raise ValueError("tiny_strides needs one stride (1 or 2) per tiny_channels entry (or none)")
        _, h, w = self.image_shape
        if self.image_features and (self.crop_shape[0] > h or self.crop_shape[1] > w):
            raise ValueError(f"crop_shape {self.crop_shape} is larger than the images {(h, w)}")
        if self.state_names and len(self.state_names) != self.state_dim:
            raise ValueError("state_names must have state_dim entries")
        if self.action_names and len(self.action_names) != self.action_dim:
            raise ValueError("action_names must have action_dim entries")
        if not 1 <= self.num_inference_steps <= self.num_train_timesteps:
            raise ValueError("num_inference_steps must be in [1, num_train_timesteps]")
        if self.diffusion_step_embed_dim % 2:
            raise ValueError("diffusion_step_embed_dim must be even")
        if self.norm_min_range < 0 or self.state_position_noise_m < 0:
            raise ValueError("norm_min_range and state_position_noise_m must be >= 0")
        if self.state_position_noise_m > 0 and not {"x", "y", "z"} <= set(self.state_names):
            raise ValueError("state_position_noise_m needs x, y and z among the state_names")
        if (self.relative_position_actions or self.relative_position_state) and not (
            {"x", "y", "z"} <= set(self.state_names) and {"x", "y", "z"} <= set(self.action_names)
        ):
            raise ValueError("relative positions need x, y and z among the state and action names")
        return self

    @property
    def image_feature_dim(self) -> int:
        """Features per image per observation step (spatial-softmax keypoints x 2)."""
        return 2 * self.spatial_softmax_num_keypoints

    @property
    def global_cond_dim(self) -> int:
        """Size of the U-Net's observation conditioning: (state + image features) x n_obs_steps."""
        return (self.state_dim + len(self.image_features) * self.image_feature_dim) * self.n_obs_steps


class TrainConfig(_Frozen):
    """Optimisation (LeRobot's diffusion preset plus diffusion_policy's EMA)."""

    steps: int = 60_000
    batch_size: int = 64
    lr: float = 1e-4
    betas: tuple[float, float] = (0.95, 0.999)
    eps: float = 1e-8
    weight_decay: float = 1e-6
    lr_scheduler: Literal["cosine", "constant"] = "cosine"
    warmup_steps: int = 500
    grad_clip_norm: float = 10.0
    use_ema: bool = True
    ema_power: float = 0.75
    ema_inv_gamma: float = 1.0
    ema_min_decay: float = 0.0
    ema_max_decay: float = 0.9999
    ema_update_after_step: int = 0
    #: "bf16" runs forward/backward under bfloat16 autocast (fp32 master weights); "no" is plain fp32
    mixed_precision: Literal["no", "bf16"] = "no"
    save_every: int = 5_000
    log_every: int = 50
    seed: int = 0
    num_workers: int = 0
    #: the last N episodes of the dataset are held out of training; the held-out chunk error
    #: (:mod:`farm_core.policy.validation`) is measured on them every ``val_every`` steps and at the end
    val_episodes: int = 0
    val_every: int = 1000
    #: noise samples (and timesteps) drawn per window and step: the image encoders run once per window,
    #: the U-Net on every draw (K > 1 trains the denoiser on more samples per image encoding)
    noise_draws: int = 1

    @model_validator(mode="after")
    def _check(self) -> TrainConfig:
        if self.steps < 0 or self.batch_size < 1:
            raise ValueError("steps must be >= 0 and batch_size >= 1")
        if self.save_every < 1 or self.log_every < 1 or self.val_every < 1:
            raise ValueError("save_every, log_every and val_every must be >= 1")
        if self.val_episodes < 0:
            raise ValueError("val_episodes must be >= 0")
        if self.noise_draws < 1:
            raise ValueError("noise_draws must be >= 1")
        if not 0 <= self.ema_min_decay <= self.ema_max_decay < 1:
            raise ValueError("need 0 <= ema_min_decay <= ema_max_decay < 1")
        return self


#: preset overrides of the policy configuration (everything else is the paper's configuration)
POLICY_PRESETS: dict[Preset, dict[str, Any]] = {
    "paper": {},
    "smoke": {
        "vision_backbone": "tiny",
        "tiny_channels": (16, 32, 32),
        "spatial_softmax_num_keypoints": 8,
        "down_dims": (32, 64, 128),
        "diffusion_step_embed_dim": 32,
    },
    "cpu": {
        "vision_backbone": "tiny",
        "tiny_channels": (16, 32, 32),
        "tiny_strides": (2, 2, 1),
        "spatial_softmax_num_keypoints": 8,
        "crop_shape": (96, 96),
        "crop_is_random": False,
        "down_dims": (64, 128, 256),
        "diffusion_step_embed_dim": 64,
        "prediction_type": "sample",
        "norm_min_range": 0.02,
        "relative_position_actions": True,
        "inference_noise_scale": 0.0,
    },
}
TRAIN_PRESETS: dict[Preset, dict[str, Any]] = {
    "paper": {},
    "smoke": {"steps": 300, "batch_size": 16, "warmup_steps": 20, "save_every": 100, "log_every": 10, "lr": 1e-3},
    "cpu": {
        "steps": 4000,
        "batch_size": 32,
        "warmup_steps": 300,
        "save_every": 1000,
        "log_every": 50,
        "lr": 1e-3,
        "val_episodes": 4,
        "val_every": 1000,
    },
}


def check_preset(preset: str) -> Preset:
    if preset not in PRESETS:
        raise ConfigurationError(f"unknown preset '{preset}' (expected one of {', '.join(PRESETS)})")
    return preset


def _validation_message(err: ValidationError) -> str:
    parts = []
    for e in err.errors():
        loc = ".".join(str(x) for x in e["loc"]) or "config"
        parts.append(f"{loc}: {e['msg']}")
    return "; ".join(parts)


def policy_config_from_dict(d: Mapping[str, Any]) -> PolicyConfig:
    """Validate a JSON-like dict; raises :class:`ConfigurationError` naming the bad field."""
    try:
        return PolicyConfig.model_validate(dict(d))
    except ValidationError as err:
        raise ConfigurationError(f"invalid policy config: {_validation_message(err)}") from err


def train_config_from_dict(d: Mapping[str, Any]) -> TrainConfig:
    try:
        return TrainConfig.model_validate(dict(d))
    except ValidationError as err:
        raise ConfigurationError(f"invalid train config: {_validation_message(err)}") from err


def features_for_variant(variant: str) -> dict[str, FeatureSpec]:
    """The dataset features a variant has according to the schema."""
    return dict(variant_schema(variant).features)


def policy_config_from_features(
    variant: str,
    features: Mapping[str, FeatureSpec],
    preset: str = "paper",
    **overrides: Any,
) -> PolicyConfig:
    """Configure the policy from a dataset's features (schema or store attrs): the image inputs are the
    features of kind ``image`` in schema order, state/action sizes and names come from their specs."""
    v = check_variant(variant)
    p = check_preset(preset)
    if STATE not in features or ACTION not in features:
        raise ConfigurationError(f"the dataset must have '{STATE}' and '{ACTION}' features (has {', '.join(features)})")
    images = tuple(n for n, s in features.items() if s.kind == "image")
    shapes = {tuple(features[n].shape) for n in images}
    if len(shapes) > 1:
        raise ConfigurationError(f"all image inputs must have one shape, got {sorted(shapes)}: rebuild the dataset")
    image_shape = (3, 96, 96)
    if shapes:
        h, w, c = next(iter(shapes))
        image_shape = (c, h, w)
    state, action = features[STATE], features[ACTION]
    d: dict[str, Any] = {
        "variant": v,
        "image_features": images,
        "image_shape": image_shape,
        "state_dim": int(state.shape[-1]),
        "action_dim": int(action.shape[-1]),
        "state_names": tuple(state.names),
        "action_names": tuple(action.names),
        **POLICY_PRESETS[p],
        **overrides,
    }
    preset_strides = POLICY_PRESETS[p].get("tiny_strides")
    if preset_strides and "tiny_channels" in overrides and "tiny_strides" not in overrides:
        # other layers than the preset's keep its last stride (the keypoint map's resolution), 2 before it
        d["tiny_strides"] = (2,) * (len(d["tiny_channels"]) - 1) + (preset_strides[-1],)
    return policy_config_from_dict(d)


def train_config_for_preset(preset: str, **overrides: Any) -> TrainConfig:
    p = check_preset(preset)
    return train_config_from_dict({**TRAIN_PRESETS[p], **{k: v for k, v in overrides.items() if v is not None}})
