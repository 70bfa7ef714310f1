"""Conditional 1D temporal U-Net with FiLM, following Diffusion Policy's ConditionalUnet1D."""

from __future__ import annotations

import contextlib
import math
from typing import Optional

import torch
import torch.nn.functional as F
from torch import nn

# At or below this batch size, inference convolutions run as one GEMM over unfolded windows: for
# T <= 16 that is several times faster than oneDNN/THNN's small-batch paths (see docs/learning.md).
SMALL_BATCH_GEMM = 8

# Kernels of the training path (grad enabled); inference (no grad) always runs the (B, C, T) path below, so rollouts and
# their batch-invariance do not depend on this choice.
#   "gemm"  (default): the whole U-Net in (B, T, C) layout, every convolution one GEMM, GroupNorm + Mish (+ FiLM) one
#           autograd node with a single exp (`_forward_btc`; 1.3x the "conv" step per CPU second at the paper dims here,
#           docs/evaluation.md "Training step profile").
#           Under bf16 autocast (TrainConfig.precision="bf16") the "conv" path runs instead.
#   "conv": the (B, C, T) modules with oneDNN convolutions and Mish as x * tanh(softplus(x)) (the step before).
#   "stock": the same modules with F.mish: the plain loop's reference (bench/train_throughput.py, tests).
# All three have the same parameters and state dict and the same math; only the rounding differs.
TRAIN_KERNELS = ("gemm", "conv", "stock")
DEFAULT_TRAIN_KERNELS = "gemm"
_KERNELS_OVERRIDE: str | None = None


@contextlib.contextmanager
def train_kernels(name: str):
    """Inside: every U-Net trains with `name`'s kernels (one of TRAIN_KERNELS), whatever its own setting."""
    global _KERNELS_OVERRIDE
    if name not in TRAIN_KERNELS:
        raise ValueError(f"train kernels must be one of {TRAIN_KERNELS}, got {name!r}")
    saved, _KERNELS_OVERRIDE = _KERNELS_OVERRIDE, name
    try:
        yield
    finally:
        _KERNELS_OVERRIDE = saved


def reference_kernels():
    """Inside: the U-Net runs stock PyTorch ops (nn.Conv1d, F.mish) with grad enabled too."""
    return train_kernels("stock")


def _kernels(own: str | None = None) -> str:
    return _KERNELS_OVERRIDE or own or DEFAULT_TRAIN_KERNELS


class Mish(nn.Mish):
    """nn.Mish with the composed form x * tanh(softplus(x)) while training with the "conv" kernels (about 1.5x
    aten::mish forward + backward, within 2 ulp of it)."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if torch.is_grad_enabled() and _kernels() != "stock":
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


# --- the time-major training path (`train_kernels="gemm"`) -------------------------------------------------------
#
# Activations stay (B, T, C) for the whole U-Net (the layout the action chunk already has), so every convolution is
# one GEMM of (B*T_out, k*C_in) windows by the (k*C_in, C_out) weight -- about twice the FLOP rate oneDNN's direct 1D
# convolutions reach on these shapes (docs/evaluation.md "Training step profile") -- and GroupNorm + Mish (+ FiLM)
# is one autograd node whose forward and backward are a handful of whole-tensor passes with a single exp (tanh and
# softplus cost about 3 ns per float on this AVX2 host, exp 1 ns, a multiply 0.2 ns). Same parameters, same math:
# only the rounding differs (tests/test_train_step.py, bench/train_throughput.py, docs/evaluation.md
# "Training step profile").

MISH_EXP_CLAMP = 20.0  # above it tanh(softplus(x)) is 1 in float32 (and in float64 to 1e-17)


def _mish_forward(x: torch.Tensor) -> tuple[torch.Tensor, tuple[torch.Tensor, ...]]:
    """mish(x) = x tanh(softplus(x)) = x n / (n + 2) with e = exp(x), n = e (e + 2) (tanh(log(1 + e)) = n / (n + 2);
    no difference of near-equal terms, so it keeps its relative precision at negative x). e is taken of x clamped at
    MISH_EXP_CLAMP, so n never overflows. Returns (mish(x), what the gradient needs)."""
    e = torch.exp(x.clamp(max=MISH_EXP_CLAMP))
    n = (e + 2).mul_(e)
    q = n + 2
    t = n.div_(q)
    return x * t, (x, e, q, t)


def _mish_backward(grad: torch.Tensor, x: torch.Tensor, e: torch.Tensor, q: torch.Tensor, t: torch.Tensor
                   ) -> torch.Tensor:
    """grad * mish'(x) = grad (t + x dt/dx), dt/dx = 4 e (e + 1) / q^2: six passes, no transcendental."""
    r = q.reciprocal()
    u = torch.addcmul(e, e, e).mul_(x).mul_(r)  # x e (e + 1) / q
    return torch.addcmul(t, u, r, value=4.0).mul_(grad)


class _MishExp(torch.autograd.Function):
    """Mish through one exp (_mish_forward), its backward without transcendentals."""

    @staticmethod
    def forward(ctx, x):
        y, saved = _mish_forward(x)
        ctx.save_for_backward(*saved)
        return y

    @staticmethod
    def backward(ctx, grad):
        return _mish_backward(grad, *ctx.saved_tensors)


def mish_exp(x: torch.Tensor) -> torch.Tensor:
    return _MishExp.apply(x)


class _GroupNormMishFiLM(torch.autograd.Function):
    """y = mish(group_norm(x; gamma, beta)) [* scale + bias] on x (B, T, C), groups of C // G channels, each
    normalized over (T, C // G) as nn.GroupNorm does on (B, C, T); scale, bias (B, C) or None.

    Mish through one exp (_mish_forward). Forward: 5 whole-tensor passes of GroupNorm (sum, centre, square, sum,
    affine), 7 of Mish, 1 of FiLM; backward 16, no transcendental."""

    @staticmethod
    def forward(ctx, x, gamma, beta, scale, bias, groups: int, eps: float):
        b, t, c = x.shape
        cg, count = c // groups, t * (c // groups)
        mean = x.sum(1).view(b, groups, cg).sum(2, keepdim=True).div_(count)  # (B, G, 1)
        d = x - mean.expand(b, groups, cg).reshape(b, 1, c)  # (B, 1, C) operands: the fast broadcasts here
        var = (d * d).sum(1).view(b, groups, cg).sum(2, keepdim=True).div_(count)
        rstd = var.add_(eps).rsqrt_()  # (B, G, 1)
        a = (rstd * gamma.view(groups, cg)).view(b, 1, c)  # the normalization and the affine scale in one factor
        h = torch.addcmul(beta, d, a)
        y, (_, e, q, tm) = _mish_forward(h)
        film = scale is not None
        out = torch.addcmul(bias[:, None], y, scale[:, None]) if film else y
        ctx.save_for_backward(d, rstd, a, gamma, h, e, q, tm, y if film else None, scale if film else None)
        ctx.groups = groups
        return out

    @staticmethod
    def backward(ctx, grad):
        d, rstd, a, gamma, h, e, q, tm, y, scale = ctx.saved_tensors
        b, t, c = d.shape
        groups = ctx.groups
        cg, count = c // groups, t * (c // groups)
        g_scale = g_bias = None
        if scale is not None:
            g_bias = grad.sum(1)
            g_scale = (grad * y).sum(1)
            grad = grad * scale[:, None]
        gh = _mish_backward(grad, h, e, q, tm)
        s1, s2 = gh.sum(1), (gh * d).sum(1)  # (B, C)
        rstd_c = rstd.expand(b, groups, cg).reshape(b, c)
        g_gamma, g_beta = (s2 * rstd_c).sum(0), s1.sum(0)
        # dx = rstd (g - mean_G(g) - xhat mean_G(g xhat)), g = dL/dxhat = gh gamma, xhat = d rstd
        m1 = (s1 * gamma).view(b, groups, cg).sum(2, keepdim=True).div_(count)
        m2 = (s2 * gamma).view(b, groups, cg).sum(2, keepdim=True).div_(count)
        coef_d = (m2 * rstd.pow(3)).neg_().expand(b, groups, cg).reshape(b, 1, c)
        coef_c = (m1 * rstd).neg_().expand(b, groups, cg).reshape(b, 1, c)
        return gh.mul_(a).addcmul_(d, coef_d).add_(coef_c), g_gamma, g_beta, g_scale, g_bias, None, None



class _ConvGemm(torch.autograd.Function):
    """A stride-1 'same' nn.Conv1d (odd k, padding k // 2) on (B, T, C_in) -> (B, T, C_out): the (B*T, k*C_in)
    windows times the (k*C_in, C_out) weight. Backward: the weight's gradient is one GEMM on the saved windows, the
    input's the windows of the output gradient times the tap-reversed weight (a 'same' convolution too). The
    windows of x are rebuilt in backward rather than kept (k times x's memory per layer)."""

    @staticmethod
    def forward(ctx, x, weight, bias):
        b, t, c = x.shape
        o, _, k = weight.shape
        cols = _windows(x, k, 1, k // 2)
        w = weight.permute(0, 2, 1).reshape(o, k * c)  # (O, k, C): the windows' order
        out = torch.addmm(bias, cols, w.t()) if bias is not None else cols @ w.t()
        ctx.save_for_backward(x, weight)  # the windows are rebuilt in backward: 1/k of the memory to keep
        ctx.has_bias = bias is not None
        return out.view(b, t, o)

    @staticmethod
    def backward(ctx, grad):
        x, weight = ctx.saved_tensors
        o, c, k = weight.shape
        b, t, _ = grad.shape
        g2 = grad.reshape(b * t, o)
        g_x = None
        if ctx.needs_input_grad[0]:
            w_rev = weight.flip(2).permute(2, 0, 1).reshape(k * o, c)  # (k, O, C), taps reversed
            g_x = (_windows(grad, k, 1, k // 2) @ w_rev).view(b, t, c)
        g_w = (g2.t() @ _windows(x, k, 1, k // 2)).view(o, k, c).permute(0, 2, 1).contiguous() if ctx.needs_input_grad[1] else None
        g_b = g2.sum(0) if ctx.has_bias and ctx.needs_input_grad[2] else None
        return g_x, g_w, g_b


def _windows(x: torch.Tensor, k: int, stride: int, pad: int) -> torch.Tensor:
    """(B, T, C) -> (B * T_out, k * C): the zero-padded windows of k steps at `stride`, step-major (j, c)."""
    b, t, c = x.shape
    xp = F.pad(x, (0, 0, pad, pad))
    t_out = (t + 2 * pad - k) // stride + 1
    return xp.as_strided((b, t_out, k, c), (xp.shape[1] * c, stride * c, c, 1)).reshape(b * t_out, k * c)


class _Im2col(torch.autograd.Function):
    """(B, T, C) -> (B * T_out, k * C): the zero-padded windows of k steps at `stride`, step-major (j, c)."""

    @staticmethod
    def forward(ctx, x, k: int, stride: int, pad: int):
        cols = _windows(x, k, stride, pad)
        ctx.shape, ctx.k, ctx.stride, ctx.pad, ctx.t_out = x.shape, k, stride, pad, cols.shape[0] // x.shape[0]
        return cols

    @staticmethod
    def backward(ctx, grad):
        b, t, c = ctx.shape
        k, stride, pad, t_out = ctx.k, ctx.stride, ctx.pad, ctx.t_out
        g = grad.view(b, t_out, k, c)
        gx = grad.new_zeros((b, t, c))
        for j in range(k):
            # output window o reads input step o * stride + j - pad: keep the o that land inside [0, t)
            lo = max(0, -((j - pad) // stride))
            hi = min(t_out - 1, (t - 1 + pad - j) // stride)
            if hi < lo:
                continue
            first = lo * stride + j - pad
            gx[:, first:first + (hi - lo) * stride + 1:stride] += g[:, lo:hi + 1, j]
        return gx, None, None, None


def _conv_btc(conv: nn.Conv1d, x: torch.Tensor) -> torch.Tensor:
    """nn.Conv1d's math on (B, T, C_in) -> (B, T_out, C_out) as one GEMM."""
    b, _, c = x.shape
    k, stride, pad = conv.kernel_size[0], conv.stride[0], conv.padding[0]
    if stride == 1 and k % 2 == 1 and pad == k // 2 and k > 1:
        return _ConvGemm.apply(x, conv.weight, conv.bias)
    if k == 1 and stride == 1 and pad == 0:
        cols, t_out = x.reshape(-1, c), x.shape[1]
        weight = conv.weight.view(conv.out_channels, c)
    else:
        cols = _Im2col.apply(x, k, stride, pad)
        t_out = cols.shape[0] // b
        weight = conv.weight.permute(0, 2, 1).reshape(conv.out_channels, k * c)  # (O, k, C): the windows' order
    out = torch.addmm(conv.bias, cols, weight.t()) if conv.bias is not None else cols @ weight.t()
    return out.view(b, t_out, conv.out_channels)


def _upsample_btc(conv: nn.ConvTranspose1d, x: torch.Tensor) -> torch.Tensor:
    """ConvTranspose1d(C, C', 4, stride 2, padding 1) on (B, T, C) -> (B, 2T, C') as one GEMM: output 2m reads
    x[m-1] (tap 3) and x[m] (tap 1), output 2m+1 reads x[m] (tap 2) and x[m+1] (tap 0), so the (B*T, 3C) windows
    [m-1, m, m+1] times a (3C, 2C') block weight give both, already interleaved in (B, T, 2, C')."""
    b, t, c = x.shape
    w, o = conv.weight, conv.out_channels  # (C, C', 4)
    zero = w.new_zeros((c, o))
    weight = torch.cat([torch.cat([w[..., 3], zero], 1), torch.cat([w[..., 1], w[..., 2]], 1),
                        torch.cat([zero, w[..., 0]], 1)], 0)  # (3C, 2C')
    cols = _Im2col.apply(x, 3, 1, 1)
    out = cols @ weight
    out = out.view(b, t, 2, o).reshape(b, 2 * t, o)
    return out if conv.bias is None else out + conv.bias


def _block_btc(block: "Conv1dBlock", x: torch.Tensor, scale=None, bias=None) -> torch.Tensor:
    conv, norm = block[0], block[1]
    return _GroupNormMishFiLM.apply(_conv_btc(conv, x), norm.weight, norm.bias, scale, bias, norm.num_groups,
                                    norm.eps)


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
                 n_groups: int = 8, step_embed_dim: int = 128, train_kernels: Optional[str] = None) -> None:
        super().__init__()
        if train_kernels is not None and train_kernels not in TRAIN_KERNELS:
            raise ValueError(f"train_kernels must be one of {TRAIN_KERNELS} or None, got {train_kernels!r}")
        self.train_kernels = train_kernels  # None: DEFAULT_TRAIN_KERNELS (a `train_kernels(...)` block overrides)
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
        if torch.is_grad_enabled() and _kernels(self.train_kernels) == "gemm" and not torch.is_autocast_enabled("cpu"):
            return self._forward_btc(sample, k, global_cond)  # (bf16 autocast keeps the "conv" path)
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

    def _forward_btc(self, sample: torch.Tensor, k: torch.Tensor, global_cond: torch.Tensor) -> torch.Tensor:
        """forward's math on (B, T, C) activations with the GEMM kernels above (the "gemm" training path)."""
        embed, lin1, _, lin2 = self.step_encoder
        cond = torch.cat([lin2(mish_exp(lin1(embed(k)))), global_cond], dim=-1)
        cond = mish_exp(cond)  # every FiLM layer's Mish sees the same condition: computed once
        x = sample.contiguous()
        skips = []
        for res1, res2, down in self.down:
            x = _residual_btc(res2, _residual_btc(res1, x, cond), cond)
            skips.append(x)
            x = x if isinstance(down, nn.Identity) else _conv_btc(down, x)
        for res in self.mid:
            x = _residual_btc(res, x, cond)
        for res1, res2, up in self.up:
            x = torch.cat([x, skips.pop()], dim=2)
            x = _upsample_btc(up, _residual_btc(res2, _residual_btc(res1, x, cond), cond))
        return _conv_btc(self.final[1], _block_btc(self.final[0], x))


def _residual_btc(block: FiLMResidualBlock1D, x: torch.Tensor, mish_cond: torch.Tensor) -> torch.Tensor:
    """FiLMResidualBlock1D.forward on (B, T, C); mish_cond: the condition after the FiLM layer's Mish."""
    linear = block.film[1]
    scale, bias = F.linear(mish_cond, linear.weight, linear.bias).chunk(2, dim=1)
    h = _block_btc(block.block2, _block_btc(block.block1, x, scale, bias))
    return h + (x if isinstance(block.residual, nn.Identity) else _conv_btc(block.residual, x))
