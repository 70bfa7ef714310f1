"""Conditional 1D temporal U-Net with FiLM, following Diffusion Policy's ConditionalUnet1D."""

from __future__ import annotations

import contextlib
import math

import torch
import torch.nn.functional as F
from torch import nn

# At or below this batch size, inference convolutions run as one GEMM over unfolded windows: for
# T <= 16 that is several times faster than oneDNN/THNN's small-batch paths (see docs/learning.md).
SMALL_BATCH_GEMM = 8

# Training (grad enabled) runs Mish as x * tanh(softplus(x)): three vectorized kernels and their autograd, about
# 1.5x faster forward + backward than aten::mish here, equal to it within 2 ulp (bench/train_throughput.py).
# Inference keeps F.mish, so rollouts and their batch-invariance are unchanged. `reference_kernels()` turns
# the training path off (the bench's plain loop and tests/test_train_step.py).
_FAST_TRAIN_KERNELS = True


@contextlib.contextmanager
def reference_kernels():
    """Inside: the U-Net runs stock PyTorch ops (F.mish) with grad enabled too."""
    global _FAST_TRAIN_KERNELS
    saved, _FAST_TRAIN_KERNELS = _FAST_TRAIN_KERNELS, False
    try:
        yield
    finally:
        _FAST_TRAIN_KERNELS = saved


class Mish(nn.Mish):
    """nn.Mish with the faster composed form while training."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if _FAST_TRAIN_KERNELS and torch.is_grad_enabled():
            return x * torch.tanh(F.softplus(x))
        return F.mish(x)


class Conv1d(nn.Conv1d):
    """nn.Conv1d (same parameters and state dict) with a GEMM path for small no-grad batches."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if torch.is_grad_enabled() or x.shape[0] > SMALL_BATCH_GEMM or self.groups != 1 \
                or self.dilation[0] != 1 or self.padding_mode != "zeros":
            return super().forward(x)
        k, pad, stride = self.kernel_size[0], self.padding[0], self.stride[0]
        weight = self.weight.reshape(self.out_channels, -1)
        if k == 1 and stride == 1:
            out = torch.matmul(weight, x)
        else:
            cols = F.pad(x, (pad, pad)).unfold(2, k, stride)  # (B, C, T_out, k)
            cols = cols.permute(0, 2, 1, 3).flatten(2)  # (B, T_out, C*k), matches weight's (C, k) order
            out = torch.matmul(cols, weight.t()).transpose(1, 2)
        return out if self.bias is None else out + self.bias[:, None]


class ConvTranspose1d(nn.ConvTranspose1d):
    """nn.ConvTranspose1d with the same GEMM path for small no-grad batches."""

    def forward(self, x: torch.Tensor, output_size=None) -> torch.Tensor:
        if torch.is_grad_enabled() or x.shape[0] > SMALL_BATCH_GEMM or self.groups != 1 or output_size is not None \
                or self.dilation[0] != 1 or self.output_padding[0] != 0:
            return super().forward(x, output_size)
        k, stride, pad = self.kernel_size[0], self.stride[0], self.padding[0]
        b, _, t = x.shape
        # y[b, t, o, j]: input step t's contribution to output position t*stride + j (before cropping)
        y = torch.matmul(x.transpose(1, 2), self.weight.reshape(self.in_channels, -1)).view(b, t, -1, k)
        full = x.new_zeros((b, self.out_channels, (t - 1) * stride + k))
        for j in range(k):
            full[:, :, j:j + (t - 1) * stride + 1:stride] += y[..., j].transpose(1, 2)
        out = full[:, :, pad:full.shape[-1] - pad]
        return out if self.bias is None else out + self.bias[:, None]


class SinusoidalStepEmbedding(nn.Module):
    def __init__(self, dim: int) -> None:
        super().__init__()
        half = dim // 2
        freqs = torch.exp(torch.arange(half, dtype=torch.float32) * -(math.log(10000.0) / max(half - 1, 1)))
        self.register_buffer("freqs", freqs, persistent=False)

    def forward(self, k: torch.Tensor) -> torch.Tensor:
        angles = k.float()[:, None] * self.freqs[None]
        return torch.cat([angles.sin(), angles.cos()], dim=-1)


class Conv1dBlock(nn.Sequential):
    def __init__(self, c_in: int, c_out: int, kernel: int, groups: int) -> None:
        super().__init__(Conv1d(c_in, c_out, kernel, padding=kernel // 2), nn.GroupNorm(groups, c_out), Mish())


class FiLMResidualBlock1D(nn.Module):
    """conv -> FiLM(scale, bias from the condition) -> conv, plus a residual 1x1 conv."""

    def __init__(self, c_in: int, c_out: int, cond_dim: int, kernel: int, groups: int) -> None:
        super().__init__()
        self.block1 = Conv1dBlock(c_in, c_out, kernel, groups)
        self.block2 = Conv1dBlock(c_out, c_out, kernel, groups)
        self.film = nn.Sequential(Mish(), nn.Linear(cond_dim, 2 * c_out))
        self.residual = Conv1d(c_in, c_out, 1) if c_in != c_out else nn.Identity()
        self.c_out = c_out

    def forward(self, x: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        scale, bias = self.film(cond).unsqueeze(-1).chunk(2, dim=1)
        h = self.block1(x) * scale + bias
        return self.block2(h) + self.residual(x)


class ConditionalUnet1D(nn.Module):
    """eps_theta(A^k, k, obs_feature). Input/output (B, H, action_dim); condition (B, global_cond_dim)."""

    def __init__(self, action_dim: int, global_cond_dim: int, down_dims: list[int], kernel_size: int = 5,
                 n_groups: int = 8, step_embed_dim: int = 128) -> None:
        super().__init__()
        self.step_encoder = nn.Sequential(SinusoidalStepEmbedding(step_embed_dim),
                                          nn.Linear(step_embed_dim, 4 * step_embed_dim), Mish(),
                                          nn.Linear(4 * step_embed_dim, step_embed_dim))
        cond_dim = step_embed_dim + global_cond_dim
        dims = [action_dim, *down_dims]
        pairs = list(zip(dims[:-1], dims[1:]))
        block = lambda a, b: FiLMResidualBlock1D(a, b, cond_dim, kernel_size, n_groups)  # noqa: E731
        self.down = nn.ModuleList()
        for i, (a, b) in enumerate(pairs):
            last = i == len(pairs) - 1
            self.down.append(nn.ModuleList([block(a, b), block(b, b),
                                            Conv1d(b, b, 3, 2, 1) if not last else nn.Identity()]))
        mid = down_dims[-1]
        self.mid = nn.ModuleList([block(mid, mid), block(mid, mid)])
        self.up = nn.ModuleList()
        for i, (a, b) in enumerate(reversed(pairs[1:])):
            self.up.append(nn.ModuleList([block(2 * b, a), block(a, a), ConvTranspose1d(a, a, 4, 2, 1)]))
        self.final = nn.Sequential(Conv1dBlock(down_dims[0], down_dims[0], kernel_size, n_groups),
                                   Conv1d(down_dims[0], action_dim, 1))

    def forward(self, sample: torch.Tensor, k: torch.Tensor, global_cond: torch.Tensor) -> torch.Tensor:
        cond = torch.cat([self.step_encoder(k), global_cond], dim=-1)
        x = sample.transpose(1, 2)
        skips = []
        for res1, res2, down in self.down:
            x = res2(res1(x, cond), cond)
            skips.append(x)
            x = down(x)
        for res in self.mid:
            x = res(x, cond)
        for res1, res2, up in self.up:
            x = torch.cat([x, skips.pop()], dim=1)
            x = up(res2(res1(x, cond), cond))
        return self.final(x).transpose(1, 2)
