"""The denoiser network and the inference wrapper that turns observation histories into actions."""

from __future__ import annotations

from typing import Optional, Union

import numpy as np
import torch
from torch import nn

from pipeline.errors import DataError
from pipeline.learning.config import TrainConfig
from pipeline.learning.encoders import build_encoder
from pipeline.learning.noise import make_inference_scheduler
from pipeline.learning.normalizer import ChunkNormalizer
from pipeline.learning.unet import ConditionalUnet1D


class DenoiserNet(nn.Module):
    """eps_theta(A^k, k, s): observation encoder + FiLM U-Net. Works on normalized tensors."""

    def __init__(self, obs_shape: tuple[int, ...], action_dim: int, cfg: TrainConfig) -> None:
        super().__init__()
        levels = len(cfg.unet.down_dims)
        if cfg.chunk.horizon % (2 ** (levels - 1)) != 0:
            raise ValueError(f"horizon {cfg.chunk.horizon} must be divisible by 2**{levels - 1} "
                             f"for down_dims {cfg.unet.down_dims}")
        self.encoder = build_encoder(tuple(obs_shape), cfg.chunk.n_obs_steps, cfg.encoder)
        self.unet = ConditionalUnet1D(action_dim, self.encoder.output_dim, list(cfg.unet.down_dims),
                                      cfg.unet.kernel_size, cfg.unet.n_groups, cfg.unet.diffusion_step_embed_dim)

    def forward(self, noisy: torch.Tensor, k: torch.Tensor, obs: torch.Tensor) -> torch.Tensor:
        return self.unet(noisy, k, self.encoder(obs))


ObsLike = Union[np.ndarray, torch.Tensor]


class DiffusionPolicy:
    """Action chunks from observation histories by DDIM sampling (EMA weights, unnormalized output).

    `nets` maps stage names to denoisers. One net ("policy") for most methods; DemoDiffusion has
    "human" and "robot": the human-data net runs the first `human_fraction` of the reverse steps.
    """

    def __init__(self, nets: dict[str, DenoiserNet], normalizer: ChunkNormalizer, cfg: TrainConfig,
                 obs_shape: tuple[int, ...], *, state_columns: Optional[list[str]] = None,
                 action_columns: Optional[list[str]] = None) -> None:
        self.nets = {name: net.eval().requires_grad_(False) for name, net in nets.items()}
        self.normalizer, self.cfg, self.obs_shape = normalizer, cfg, tuple(obs_shape)
        self.state_columns, self.action_columns = list(state_columns or []), list(action_columns or [])
        self.scheduler = make_inference_scheduler(cfg.diffusion)
        self._action_dim = int(normalizer.action.scale.numel())

    @property
    def n_obs_steps(self) -> int:
        return self.cfg.chunk.n_obs_steps

    def set_inference_steps(self, steps: int) -> None:
        self.scheduler.set_timesteps(int(steps))

    def _stage_for_step(self, index: int, total: int) -> DenoiserNet:
        if "policy" in self.nets:
            return self.nets["policy"]
        n_human = int(round(self.cfg.demodiffusion_human_fraction * total))
        return self.nets["human"] if index < n_human else self.nets["robot"]

    def _prepare_obs(self, obs: ObsLike) -> torch.Tensor:
        x = torch.as_tensor(np.asarray(obs) if not isinstance(obs, torch.Tensor) else obs, dtype=torch.float32)
        obs_rank = 1 + len(self.obs_shape)
        if x.dim() == obs_rank:  # (T, *obs_shape): one history
            x = x.unsqueeze(0)
        if x.dim() != obs_rank + 1:
            raise DataError(f"observation history has shape {tuple(x.shape)}; expected (T, *{self.obs_shape}) "
                            "or (B, T, ...)", field="obs")
        n = self.n_obs_steps
        if x.shape[1] < n:  # episode start: repeat the first state, as training padding does
            x = torch.cat([x[:, :1].expand(-1, n - x.shape[1], *x.shape[2:]), x], dim=1)
        return self.normalizer.normalize_obs(x[:, -n:])

    @torch.inference_mode()
    def predict_chunk(self, obs: ObsLike, *, seed: Optional[int] = None,
                      generator: Optional[torch.Generator] = None) -> np.ndarray:
        """Full predicted chunk (B, H, action_dim), or (H, action_dim) for a single history.

        obs: (T, obs_dim) or (B, T, obs_dim) most recent states (raw units); the last n_obs_steps
        are used, and shorter histories are front-padded with their first state.
        """
        single = (obs.dim() if isinstance(obs, torch.Tensor) else np.asarray(obs).ndim) == 1 + len(self.obs_shape)
        obs_n = self._prepare_obs(obs)
        if generator is None:
            generator = torch.Generator().manual_seed(0 if seed is None else int(seed))
        batch = obs_n.shape[0]
        x = torch.randn((batch, self.cfg.chunk.horizon, self._action_dim), generator=generator)
        features = {name: net.encoder(obs_n) for name, net in self.nets.items()}
        timesteps = self.scheduler.timesteps
        for i, t in enumerate(timesteps):
            net = self._stage_for_step(i, len(timesteps))
            name = next(n for n, v in self.nets.items() if v is net)
            eps = net.unet(x, t.expand(batch), features[name])
            x = self.scheduler.step(eps, t, x).prev_sample
        actions = self.normalizer.action.unnormalize(x).numpy()
        return actions[0] if single else actions

    def predict_action(self, obs: ObsLike, **kwargs) -> np.ndarray:
        """The n_action_steps actions to execute now: chunk[n_obs_steps-1 : n_obs_steps-1+n_action_steps]."""
        chunk = self.predict_chunk(obs, **kwargs)
        start = self.n_obs_steps - 1
        return chunk[..., start:start + self.cfg.chunk.n_action_steps, :]

    @classmethod
    def load(cls, path, *, use_ema: bool = True) -> "DiffusionPolicy":
        from pipeline.learning.training import load_policy

        return load_policy(path, use_ema=use_ema)
