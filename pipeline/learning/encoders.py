"""Observation encoders: (B, n_obs_steps, *obs_shape) -> (B, output_dim) features.

Both the policy and the embodiment classifier build their encoder with `build_encoder`, so a new
encoder (the masked-image GroupNorm CNN of the segmentation issue) plugs in for both by calling

    register_encoder("masked_image_cnn", factory)

where `factory(obs_shape, n_obs_steps, cfg: EncoderConfig) -> nn.Module` returns a module with an
integer `output_dim` attribute. Use nn.GroupNorm, not BatchNorm, so EMA weights stay valid.
"""

from __future__ import annotations

from typing import Callable, Protocol, runtime_checkable

import torch
from torch import nn

from pipeline.learning.config import EncoderConfig


@runtime_checkable
class ObservationEncoder(Protocol):
    output_dim: int

    def __call__(self, obs: torch.Tensor) -> torch.Tensor: ...


EncoderFactory = Callable[[tuple[int, ...], int, EncoderConfig], nn.Module]
_REGISTRY: dict[str, EncoderFactory] = {}
IMAGE_ENCODERS: set[str] = set()


def register_encoder(name: str, factory: EncoderFactory, *, image: bool = False) -> None:
    """Make `name` available to EncoderConfig.name. `image=True` marks encoders for image states."""
    _REGISTRY[name] = factory
    if image:
        IMAGE_ENCODERS.add(name)


def registered_encoders() -> list[str]:
    return sorted(_REGISTRY)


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


register_encoder("lowdim_identity", lambda shape, n, cfg: LowDimIdentityEncoder(shape, n))
register_encoder("lowdim_mlp", lambda shape, n, cfg: LowDimMLPEncoder(shape, n, list(cfg.hidden_dims),
                                                                       cfg.output_dim))


def build_encoder(obs_shape: tuple[int, ...], n_obs_steps: int, cfg: EncoderConfig) -> nn.Module:
    if cfg.name not in _REGISTRY:
        # The image encoders live with the perception stage and register on import.
        import importlib

        importlib.import_module("pipeline.perception.encoder")
    if cfg.name not in _REGISTRY:
        raise ValueError(f"unknown observation encoder {cfg.name!r}; registered: {registered_encoders()} "
                         "(image encoders arrive with the segmentation stage via register_encoder)")
    encoder = _REGISTRY[cfg.name](tuple(obs_shape), n_obs_steps, cfg)
    if not isinstance(getattr(encoder, "output_dim", None), int):
        raise TypeError(f"encoder {cfg.name!r} must expose an integer output_dim")
    return encoder
