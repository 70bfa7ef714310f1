"""Observation encoders: (B, n_obs_steps, *obs_shape) -> (B, output_dim) features.

Both the policy and the embodiment classifier build their encoder with `build_encoder` from the static
table `ENCODERS`: name -> factory(obs_shape, n_obs_steps, cfg: EncoderConfig) -> nn.Module with an integer
`output_dim`. A new encoder is one more row. Use nn.GroupNorm, not BatchNorm, so EMA weights stay valid.
"""

from __future__ import annotations

from typing import Callable, Protocol, runtime_checkable

import torch
from torch import nn

from pipeline.learning.image_encoder import MaskedImageEncoder
from pipeline.learning.learning_config import EncoderConfig


@runtime_checkable
class ObservationEncoder(Protocol):
    output_dim: int

    def __call__(self, obs: torch.Tensor) -> torch.Tensor: ...


EncoderFactory = Callable[[tuple[int, ...], int, EncoderConfig], nn.Module]


class LowDimIdentityEncoder(nn.Module):
    """Flattened, already-normalized low-dimensional states (Diffusion Policy's default)."""

    def __init__(self, obs_shape: tuple[int, ...], n_obs_steps: int) -> None:
        super().__init__()
        self.output_dim = int(n_obs_steps * torch.Size(obs_shape).numel())

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return obs.flatten(1)


class LowDimMLPEncoder(nn.Module):
    def __init__(self, obs_shape: tuple[int, ...], n_obs_steps: int, hidden_dims: list[int], output_dim: int):
        super().__init__()
        dims = [int(n_obs_steps * torch.Size(obs_shape).numel()), *hidden_dims, output_dim]
        layers: list[nn.Module] = []
        for a, b in zip(dims[:-1], dims[1:]):
            layers += [nn.Linear(a, b), nn.Mish()]
        self.net = nn.Sequential(*layers[:-1])
        self.output_dim = int(output_dim)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.net(obs.flatten(1))


def _masked_image(proprio: bool) -> EncoderFactory:
    def factory(shape, n, cfg: EncoderConfig) -> nn.Module:
        return MaskedImageEncoder(shape, n, cfg.output_dim, int(cfg.kwargs.get("proprio_dim", 7)) if proprio else 0,
                                  tuple(cfg.kwargs.get("widths", (32, 64, 128))))
    return factory


ENCODERS: dict[str, EncoderFactory] = {
    "lowdim_identity": lambda shape, n, cfg: LowDimIdentityEncoder(shape, n),
    "lowdim_mlp": lambda shape, n, cfg: LowDimMLPEncoder(shape, n, list(cfg.hidden_dims), cfg.output_dim),
    # obs (C, H, W) masked images in [0, 1]; the proprio variant packs q_t in one extra plane.
    "masked_image_cnn": _masked_image(proprio=False),
    "masked_image_proprio_cnn": _masked_image(proprio=True),
}
IMAGE_ENCODERS = frozenset({"masked_image_cnn", "masked_image_proprio_cnn"})


def build_encoder(obs_shape: tuple[int, ...], n_obs_steps: int, cfg: EncoderConfig) -> nn.Module:
    if cfg.name not in ENCODERS:
        raise ValueError(f"unknown observation encoder {cfg.name!r}; known: {sorted(ENCODERS)}")
    encoder = ENCODERS[cfg.name](tuple(obs_shape), n_obs_steps, cfg)
    if not isinstance(getattr(encoder, "output_dim", None), int):
        raise TypeError(f"encoder {cfg.name!r} must expose an integer output_dim")
    return encoder
