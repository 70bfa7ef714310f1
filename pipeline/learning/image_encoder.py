"""Image encoders for the learning core (Diffusion Policy's ResNet-style CNN, with GroupNorm, no torchvision).

Listed in pipeline.learning.encoders.ENCODERS (image encoders):
- `masked_image_cnn`: obs (C, H, W) images in [0, 1] (the motiontracks baseline's image state).
- `masked_image_proprio_cnn`: obs (C + 1, H, W): C image planes plus one plane whose first
  `proprio_dim` entries (row-major) hold the proprioceptive state q_t (see image_chunks.pack_proprio).
  The paper's own input: masked image + proprioception.
Each observation step is encoded by the shared CNN; the step features are concatenated.
"""

from __future__ import annotations

import torch
from torch import nn


def _groups(channels: int) -> int:
    for g in (8, 4, 2, 1):
        if channels % g == 0:
            return g
    return 1


class _ResBlock(nn.Module):
    def __init__(self, cin: int, cout: int, stride: int) -> None:
        super().__init__()
        self.body = nn.Sequential(
            nn.Conv2d(cin, cout, 3, stride, 1, bias=False), nn.GroupNorm(_groups(cout), cout), nn.Mish(),
            nn.Conv2d(cout, cout, 3, 1, 1, bias=False), nn.GroupNorm(_groups(cout), cout))
        self.skip = nn.Identity() if cin == cout and stride == 1 else nn.Sequential(
            nn.Conv2d(cin, cout, 1, stride, bias=False), nn.GroupNorm(_groups(cout), cout))
        self.act = nn.Mish()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.act(self.body(x) + self.skip(x))


class SpatialSoftmax(nn.Module):
    """Expected (x, y) of each feature map's softmax, as in Diffusion Policy's image encoder."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, c, h, w = x.shape
        attn = torch.softmax(x.flatten(2), dim=-1).view(b, c, h, w)
        ys = torch.linspace(-1, 1, h, device=x.device, dtype=x.dtype)
        xs = torch.linspace(-1, 1, w, device=x.device, dtype=x.dtype)
        return torch.cat([(attn.sum(2) * xs).sum(-1), (attn.sum(3) * ys).sum(-1)], dim=1)


class ImageCNN(nn.Module):
    """(B, C, H, W) in [0, 1] -> (B, feature_dim)."""

    def __init__(self, in_channels: int, feature_dim: int, widths=(32, 64, 128)) -> None:
        super().__init__()
        layers: list[nn.Module] = [nn.Conv2d(in_channels, widths[0], 5, 2, 2, bias=False),
                                   nn.GroupNorm(_groups(widths[0]), widths[0]), nn.Mish()]
        cin = widths[0]
        for w in widths:
            layers.append(_ResBlock(cin, w, 2 if w != widths[0] else 1))
            cin = w
        self.trunk = nn.Sequential(*layers)
        self.pool = SpatialSoftmax()
        self.head = nn.Sequential(nn.Linear(2 * cin, feature_dim), nn.Mish())

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.head(self.pool(self.trunk(x * 2.0 - 1.0)))


class MaskedImageEncoder(nn.Module):
    """(B, n_obs_steps, C[+1], H, W) -> (B, n_obs_steps * (feature_dim [+ proprio features]))."""

    def __init__(self, obs_shape: tuple[int, ...], n_obs_steps: int, feature_dim: int = 64,
                 proprio_dim: int = 0, widths=(32, 64, 128)) -> None:
        super().__init__()
        if len(obs_shape) != 3:
            raise ValueError(f"image encoder needs (C, H, W) observations, got {obs_shape}")
        channels = obs_shape[0] - (1 if proprio_dim else 0)
        if proprio_dim and proprio_dim > obs_shape[1] * obs_shape[2]:
            raise ValueError("proprio_dim does not fit in one image plane")
        self.channels, self.proprio_dim = channels, int(proprio_dim)
        self.cnn = ImageCNN(channels, feature_dim, widths)
        self.proprio = nn.Sequential(nn.Linear(proprio_dim, 64), nn.Mish()) if proprio_dim else None
        self.output_dim = int(n_obs_steps * (feature_dim + (64 if proprio_dim else 0)))

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        b, n = obs.shape[:2]
        flat = obs.flatten(0, 1)
        feats = self.cnn(flat[:, :self.channels])
        if self.proprio is not None:
            q = flat[:, self.channels].flatten(1)[:, :self.proprio_dim]
            feats = torch.cat([feats, self.proprio(q)], dim=-1)
        return feats.view(b, n * feats.shape[-1])
