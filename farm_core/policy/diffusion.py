"""The diffusion policy (Chi et al., as LeRobot's ``DiffusionPolicy``) for every FARM variant.

Training: :meth:`DiffusionPolicy.compute_loss` on a batch of windows as served by
:class:`farm_core.datasets.training.WindowDataset` (raw values; normalisation happens here). Inference:
:meth:`DiffusionPolicy.predict_chunk` (one observation window -> the next ``n_action_steps`` actions) and
the streaming :meth:`DiffusionPolicy.select_action` (one observation per call, LeRobot's queues).
"""

from __future__ import annotations

from collections import deque
from collections.abc import Mapping
from typing import Any

import numpy as np
import numpy.typing as npt
import torch
from diffusers.schedulers.scheduling_ddim import DDIMScheduler
from diffusers.schedulers.scheduling_ddpm import DDPMScheduler
from torch import Tensor, nn

from farm_core.datasets.schema import ACTION, STATE, Stats
from farm_core.errors import DataError
from farm_core.policy.config import PolicyConfig
from farm_core.policy.normalize import Normalizer
from farm_core.policy.relative import RELATIVE_ACTION, RELATIVE_STATE, RelativePositions, position_indices
from farm_core.policy.unet import ConditionalUnet1d
from farm_core.policy.vision import RgbEncoder

ObservationWindow = Mapping[str, "npt.NDArray[Any] | Tensor"]


def make_scheduler(config: PolicyConfig, kind: str) -> DDPMScheduler | DDIMScheduler:
    """The diffusers noise scheduler ``kind`` ("DDPM" or "DDIM") of the configured diffusion process."""
    kwargs: dict[str, Any] = {
        "num_train_timesteps": config.num_train_timesteps,
        "beta_start": config.beta_start,
        "beta_end": config.beta_end,
        "beta_schedule": config.beta_schedule,
        "clip_sample": config.clip_sample,
        "clip_sample_range": config.clip_sample_range,
        "prediction_type": config.prediction_type,
    }
    if kind == "DDPM":
        return DDPMScheduler(**kwargs)
    return DDIMScheduler(**kwargs)


class DiffusionPolicy(nn.Module):
    """Observation window -> action trajectory by denoising, conditioned on state and image features.

    ``stats`` are the dataset statistics (:class:`farm_core.datasets.schema.Stats` per feature); they are
    kept as buffers, so they are saved with the weights.
    """

    def __init__(self, config: PolicyConfig, stats: Mapping[str, Stats]) -> None:
        super().__init__()
        self.config = config
        self.stats = dict(stats)
        relative = config.relative_position_actions or config.relative_position_state
        #: positions relative to the current one (None: absolute, the dataset's own)
        self.relative = RelativePositions(config.state_names, config.action_names) if relative else None
        self._action_key = RELATIVE_ACTION if config.relative_position_actions else ACTION
        self._state_key = RELATIVE_STATE if config.relative_position_state else STATE
        for key in {self._action_key, self._state_key} - {ACTION, STATE}:
            if key not in self.stats:
                raise DataError(
                    f"a policy with relative positions needs '{key}' statistics "
                    "(farm_core.policy.relative.policy_stats of the training windows)"
                )
        self.normalizer = Normalizer(
            stats, config.image_features, (self._state_key, self._action_key), config.norm_min_range
        )
        self.rgb_encoders = nn.ModuleList([RgbEncoder(config) for _ in config.image_features])
        self.unet = ConditionalUnet1d(config)
        self.noise_scheduler = make_scheduler(config, "DDPM")
        self.inference_scheduler = make_scheduler(config, config.inference_scheduler)
        self._fast: Any = None
        self.reset()

    # ------------------------------------------------------------------ shared
    def reset(self) -> None:
        """Forget the streaming queues (call at the start of every rollout)."""
        self._obs_queue: deque[dict[str, Tensor]] = deque(maxlen=self.config.n_obs_steps)
        self._action_queue: deque[npt.NDArray[np.float32]] = deque(maxlen=self.config.n_action_steps)

    @property
    def device(self) -> torch.device:
        return next(self.parameters()).device

    def num_parameters(self) -> int:
        return sum(p.numel() for p in self.parameters())

    def normalize_batch(self, batch: Mapping[str, Tensor]) -> dict[str, Tensor]:
        """Raw batch (images in [0, 1]) -> normalised copies of the features the policy uses."""
        out: dict[str, Tensor] = {
            name: self.normalizer.normalize(name, batch[name]) for name in self.config.image_features
        }
        out[STATE] = self.normalized_state(batch[STATE])
        if ACTION in batch:
            action = batch[ACTION]
            if self._action_key == RELATIVE_ACTION:
                assert self.relative is not None
                action = self.relative.to_relative(action, batch[STATE])
            out[ACTION] = self.normalizer.normalize(self._action_key, action)
        return out

    def normalized_state(self, state: Tensor) -> Tensor:
        """Raw ``state (B, n_obs, D)`` -> the normalised state the policy is conditioned on (positions
        relative to the current one with ``relative_position_state``)."""
        if self._state_key == RELATIVE_STATE:
            assert self.relative is not None
            state = self.relative.state_to_relative(state)
        return self.normalizer.normalize(self._state_key, state)

    def image_features(self, batch_norm: Mapping[str, Tensor]) -> Tensor:
        """``(B, n_obs, n_images * feature_dim)`` from normalised images ``(B, n_obs, C, H, W)``."""
        b, s = batch_norm[STATE].shape[:2]
        feats = []
        for name, enc in zip(self.config.image_features, self.rgb_encoders, strict=True):
            img = batch_norm[name]
            feats.append(enc(img.reshape(b * s, *img.shape[2:])).reshape(b, s, -1))
        return torch.cat(feats, dim=-1)

    def global_conditioning(self, batch_norm: Mapping[str, Tensor]) -> Tensor:
        """``(B, global_cond_dim)``: per observation step [state, image features], flattened over steps."""
        state = batch_norm[STATE]
        parts = [state]
        if self.config.image_features:
            parts.append(self.image_features(batch_norm))
        return torch.cat(parts, dim=-1).flatten(start_dim=1)

    # ---------------------------------------------------------------- training
    def compute_loss(self, batch: Mapping[str, Tensor], generator: torch.Generator | None = None) -> Tensor:
        """The DDPM training loss (MSE on the noise, or on the sample) of a raw batch.

        ``batch``: images ``(B, n_obs, C, H, W)`` in [0, 1], ``observation.state (B, n_obs, D)``,
        ``action (B, horizon, A)`` and optionally ``action_is_pad (B, horizon)``.
        """
        nb, global_cond = self._conditioned(batch)
        trajectory = nb[ACTION]
        noise = torch.randn(trajectory.shape, generator=generator, device=trajectory.device)
        timesteps = torch.randint(
            0, self.config.num_train_timesteps, (trajectory.shape[0],), generator=generator, device=trajectory.device
        ).long()
        return self._denoising_loss(batch, nb, global_cond, noise, timesteps)

    def loss_with_draws(self, batch: Mapping[str, Tensor], noise: Tensor, timesteps: Tensor) -> Tensor:
        """:meth:`compute_loss` with the noise and timesteps given instead of drawn (equal to it when they
        are what it would draw).

        ``noise`` may hold K draws per row (``(B * K, horizon, A)``, row i's at ``i * K ..``, with
        ``timesteps (B * K,)``): the observation features are computed once per row and denoising is
        trained on all K, which multiplies the denoising signal per (costly) image encoding."""
        nb, global_cond = self._conditioned(batch)
        return self._denoising_loss(batch, nb, global_cond, noise, timesteps)

    def _conditioned(self, batch: Mapping[str, Tensor]) -> tuple[dict[str, Tensor], Tensor]:
        """The normalised batch and its global conditioning, after checking the batch's horizons."""
        cfg = self.config
        if batch[ACTION].shape[1] != cfg.horizon or batch[STATE].shape[1] != cfg.n_obs_steps:
            raise DataError(
                f"batch has action horizon {batch[ACTION].shape[1]} and {batch[STATE].shape[1]} observation steps; "
                f"the policy needs {cfg.horizon} and {cfg.n_obs_steps}: build the WindowDataset with those"
            )
        nb = self.normalize_batch(batch)
        if self.training and cfg.position_state_dropout > 0:
            nb[STATE] = self._drop_positions(nb[STATE], cfg.position_state_dropout)
        return nb, self.global_conditioning(nb)

    def _drop_positions(self, state_norm: Tensor, p: float) -> Tensor:
        """Normalised ``state (B, n_obs, D)`` with x, y, z zeroed (mid-range) in each window with
        probability ``p``."""
        cols = position_indices(self.config.state_names, "state")
        hide = torch.rand(state_norm.shape[0], device=state_norm.device) < p
        mask = torch.zeros(state_norm.shape[0], 1, state_norm.shape[-1], dtype=torch.bool, device=state_norm.device)
        mask[:, :, cols] = hide[:, None, None]
        return state_norm.masked_fill(mask, 0.0)

    def _denoising_loss(
        self,
        batch: Mapping[str, Tensor],
        nb: Mapping[str, Tensor],
        global_cond: Tensor,
        noise: Tensor,
        timesteps: Tensor,
    ) -> Tensor:
        """The loss of denoising ``nb``'s action trajectory from ``noise`` at ``timesteps`` (K draws per row
        when ``noise`` has K times the rows, see :meth:`loss_with_draws`)."""
        cfg = self.config
        trajectory = nb[ACTION]
        k = noise.shape[0] // trajectory.shape[0]
        if k * trajectory.shape[0] != noise.shape[0]:
            raise DataError(f"{noise.shape[0]} noise draws do not divide among {trajectory.shape[0]} rows")
        if k > 1:
            global_cond = global_cond.repeat_interleave(k, dim=0)
            trajectory = trajectory.repeat_interleave(k, dim=0)
        noisy = self.noise_scheduler.add_noise(trajectory, noise, timesteps)  # type: ignore[arg-type]
        pred = self.unet(noisy, timesteps, global_cond)
        target = noise if cfg.prediction_type == "epsilon" else trajectory
        loss = torch.nn.functional.mse_loss(pred.float(), target, reduction="none")
        if cfg.do_mask_loss_for_padding and "action_is_pad" in batch:
            loss = loss * (~batch["action_is_pad"]).repeat_interleave(k, dim=0).unsqueeze(-1)
        return loss.mean()

    # --------------------------------------------------------------- inference
    def initial_noise(self, batch_size: int, generator: torch.Generator | None = None) -> Tensor:
        """The sampler's starting sample ``(B, horizon, action_dim)``: standard normal (drawn on the CPU so
        seeds agree across devices) times ``config.inference_noise_scale``."""
        cfg = self.config
        noise = torch.randn((batch_size, cfg.horizon, cfg.action_dim), generator=generator)
        if cfg.inference_noise_scale != 1.0:
            noise = noise * cfg.inference_noise_scale
        return noise.to(self.device)

    def conditional_sample(
        self, global_cond: Tensor, noise: Tensor | None = None, generator: torch.Generator | None = None
    ) -> Tensor:
        """Denoise from ``noise`` (or fresh noise) with the inference scheduler: normalised ``(B, horizon, A)``."""
        sample = noise if noise is not None else self.initial_noise(global_cond.shape[0], generator)
        sched = self.inference_scheduler
        sched.set_timesteps(self.config.num_inference_steps)
        for t in sched.timesteps:
            ts = torch.full((sample.shape[0],), int(t), dtype=torch.long, device=sample.device)
            eps = self.unet(sample, ts, global_cond)
            sample = sched.step(eps, int(t), sample, generator=generator).prev_sample  # type: ignore[union-attr]
        return sample

    def generate_actions(
        self, batch: Mapping[str, Tensor], noise: Tensor | None = None, generator: torch.Generator | None = None
    ) -> Tensor:
        """Raw observation batch -> the executed part of the trajectory, raw units ``(B, n_action_steps, A)``."""
        cfg = self.config
        if self._fast is not None:
            actions_norm = self._fast.sample(batch, noise=noise, generator=generator)
        else:
            nb = self.normalize_batch(batch)
            actions_norm = self.conditional_sample(self.global_conditioning(nb), noise=noise, generator=generator)
        start = cfg.n_obs_steps - 1
        executed = actions_norm[:, start : start + cfg.n_action_steps]
        actions = self.normalizer.unnormalize(self._action_key, executed.float())
        if self._action_key == RELATIVE_ACTION:
            assert self.relative is not None
            actions = self.relative.to_absolute(actions, batch[STATE].to(actions.device))
        return actions

    def observation_batch(self, obs: ObservationWindow) -> dict[str, Tensor]:
        """One observation window as a raw batch of 1 on the policy's device (see :meth:`predict_chunk`)."""
        cfg = self.config
        out: dict[str, Tensor] = {}
        for name in (*cfg.image_features, STATE):
            if name not in obs:
                raise DataError(f"observation lacks '{name}' (the {cfg.variant} policy needs {', '.join(obs)})")
            value = obs[name]
            t = torch.as_tensor(np.asarray(value)) if not isinstance(value, Tensor) else value
            if t.shape[0] != cfg.n_obs_steps:
                raise DataError(f"'{name}' has {t.shape[0]} steps; the policy needs {cfg.n_obs_steps}")
            if name in cfg.image_features:
                if t.dtype == torch.uint8:  # (n_obs, H, W, 3) device images
                    t = t.permute(0, 3, 1, 2).float().div(255.0)
                if tuple(t.shape[1:]) != cfg.image_shape:
                    raise DataError(
                        f"'{name}' has shape {tuple(t.shape[1:])} per step, the policy needs (H, W, 3) uint8 of "
                        f"{cfg.image_shape[1]}x{cfg.image_shape[2]} (or (3, H, W) float): resize as the dataset does"
                    )
            elif tuple(t.shape[1:]) != (cfg.state_dim,):
                raise DataError(f"'{name}' has shape {tuple(t.shape)}, expected ({cfg.n_obs_steps}, {cfg.state_dim})")
            out[name] = t.to(self.device, torch.float32).unsqueeze(0)
        return out

    @torch.inference_mode()
    def predict_chunk(
        self, obs: ObservationWindow, noise: Tensor | None = None, generator: torch.Generator | None = None
    ) -> npt.NDArray[np.float32]:
        """The next ``n_action_steps`` (16) actions for one observation window.

        ``obs`` = ``{feature: array}`` for every input of the variant, oldest step first, each with the
        ``n_obs_steps`` (2) time axis first:

        - image features (``observation.image``, ``observation.force_image``, ``observation.tactile_image``):
          ``(2, 96, 96, 3)`` uint8 RGB as served by the devices/dataset builder (a float tensor
          ``(2, 3, 96, 96)`` in [0, 1] is accepted too);
        - ``observation.state``: ``(2, state_dim)`` float in the dataset's raw units (components as in
          :data:`farm_core.datasets.schema.STATE_NAMES`).

        Returns ``(n_action_steps, action_dim)`` float32 raw actions (components as in
        :data:`farm_core.datasets.schema.ACTION_NAMES`); the first one is for the current step. The policy
        is put in eval mode (centre crop). ``noise`` ``(1, horizon, action_dim)`` or ``generator`` fix the
        initial sample.
        """
        self.eval()
        actions = self.generate_actions(self.observation_batch(obs), noise=noise, generator=generator)
        return actions[0].float().cpu().numpy().astype(np.float32)

    @torch.inference_mode()
    def select_action(
        self, obs: Mapping[str, npt.NDArray[Any] | Tensor], generator: torch.Generator | None = None
    ) -> npt.NDArray[np.float32]:
        """Streaming control: one observation (no time axis: images ``(96, 96, 3)`` uint8, state ``(D,)``)
        per call -> the action ``(action_dim,)`` to execute now.

        Keeps the last ``n_obs_steps`` observations (the first call repeats its observation to fill the
        queue, as LeRobot does) and a queue of actions; a new chunk is predicted when the queue is empty.
        Call :meth:`reset` between rollouts.
        """
        step: dict[str, Tensor] = {}
        for name in (*self.config.image_features, STATE):
            if name not in obs:
                raise DataError(f"observation lacks '{name}'")
            v = obs[name]
            step[name] = v if isinstance(v, Tensor) else torch.as_tensor(np.asarray(v))
        if not self._obs_queue:
            while len(self._obs_queue) < self.config.n_obs_steps:
                self._obs_queue.append(step)
        else:
            self._obs_queue.append(step)
        if not self._action_queue:
            window = {n: torch.stack([o[n] for o in self._obs_queue]) for n in step}
            self._action_queue.extend(list(self.predict_chunk(window, generator=generator)))
        return self._action_queue.popleft()

    def set_fast_inference(self, sampler: Any) -> None:
        """Route :meth:`generate_actions` through an optimised sampler (see :mod:`farm_core.policy.fast`),
        or back to the reference path with ``None``."""
        self._fast = sampler
