"""The policy's side of the closed loop: its noise seeds and its calls, one episode at a time (`plan_actions`) or
for every episode that re-plans at once (`sample_actions_batched`), equal bit for bit.

Rollout r is seeded r unless told otherwise (the bench's convention); re-plan k of the rollout seeded s samples
with noise seed `noise_seed(s, k)`. Every policy call here runs at one intra-op torch thread (`one_torch_thread`):
a multi-threaded GEMM of a batch-1 product splits its reduction across threads, so a B = 1 chunk at 2 threads
differs from the same chunk at 1 thread (~2e-6, enough to change an outcome), while a batched product is split by
sample. The batched sampler's arithmetic is batch-invariant (`BatchInvariantMatmuls`), so row i of a batched call
equals the single call for episode i (tested, at real U-Net dims and at more than one torch thread).
"""

from __future__ import annotations

from contextlib import contextmanager
from typing import Iterator, Optional, Sequence

import numpy as np
import torch
import torch.nn.functional as F
from torch.overrides import TorchFunctionMode


def noise_seed(seed: int, replan: int) -> int:
    """The policy's sampling seed at re-plan `replan` of the rollout seeded `seed`."""
    return int(seed) * 100003 + int(replan)


@contextmanager
def one_torch_thread() -> Iterator[None]:
    """Run the block at one intra-op torch thread (restored after): policy sampling is then the
    same computation whatever torch.get_num_threads() is (see the module docstring)."""
    n = torch.get_num_threads()
    if n == 1:
        yield
        return
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(n)


def plan_actions(policy, history: np.ndarray, seed: int) -> np.ndarray:
    """The n_action_steps actions for one observation history, sampled with noise seed `seed`:
    `policy.predict_action` at one torch thread, so equal bit for bit to row i of
    `sample_actions_batched` (the bench's path) at any torch thread count."""
    with one_torch_thread():
        return policy.predict_action(history, seed=seed)



class BatchInvariantMatmuls(TorchFunctionMode):
    """Inside: every matrix product of a batched forward is done per sample (torch.bmm slices with
    the shapes a batch-1 call has), so each row's result does not depend on the batch size.

    oneDNN/MKL pick different GEMM kernels (different summation orders) for different M: a
    linear layer at M = B differs from M = 1 by ~1e-5, and a convolution lowered to one GEMM over
    B*T rows differs from T rows. Here: F.linear and torch.matmul with one side batched become
    torch.bmm over per-sample slices; F.conv1d / F.conv_transpose1d (the U-Net's large-batch path)
    become the same unfold-GEMM as its small-batch path (pipeline.learning.unet.Conv1d), in bmm.
    Transcendental element-wise ops (Mish, sin, exp, ...) take SIMD lanes or a scalar tail by an
    element's position in the whole tensor, and the two differ in the last bit: they run per sample
    unless a sample's size is a multiple of _LANE_BLOCK (then every element is in a full vector
    either way). Exact ops (add, mul, GroupNorm's per-group sums) are per-sample already. Inference only.
    """

    def __torch_function__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        if func in _TRANSCENDENTAL:
            x = args[0] if args else None
            if isinstance(x, torch.Tensor) and x.dim() >= 2 and x.shape[0] > 1 and x[0].numel() % _LANE_BLOCK:
                return torch.cat([func(x[i:i + 1], *args[1:], **kwargs) for i in range(x.shape[0])])
            return func(*args, **kwargs)
        if func is F.linear:
            return _linear(*args, **kwargs)
        if func is torch.matmul or func is torch.Tensor.matmul or func is torch.Tensor.__matmul__:
            out = _matmul(*args, **kwargs)
            if out is not None:
                return out
        if func is F.conv1d:
            out = _conv1d(*args, **kwargs)
            if out is not None:
                return out
        if func is F.conv_transpose1d:
            out = _conv_transpose1d(*args, **kwargs)
            if out is not None:
                return out
        return func(*args, **kwargs)


_LANE_BLOCK = 64  # floats: a multiple of every SIMD loop step (AVX-512: 2 x 16)
_TRANSCENDENTAL = frozenset([
    F.mish, F.silu, F.gelu, F.softplus, F.elu, torch.tanh, torch.sigmoid, torch.exp, torch.log, torch.log1p,
    torch.sin, torch.cos, torch.Tensor.tanh, torch.Tensor.sigmoid, torch.Tensor.exp, torch.Tensor.log,
    torch.Tensor.log1p, torch.Tensor.sin, torch.Tensor.cos])


def _linear(x: torch.Tensor, weight: torch.Tensor, bias: Optional[torch.Tensor] = None) -> torch.Tensor:
    b = x.shape[0]
    rows = x.reshape(b, -1, x.shape[-1])
    out = torch.bmm(rows, weight.t().expand(b, -1, -1))
    if bias is not None:
        out = out + bias
    return out.reshape(*x.shape[:-1], weight.shape[0])


def _matmul(a: torch.Tensor, b: torch.Tensor, **kwargs) -> Optional[torch.Tensor]:
    if kwargs:
        return None
    if a.dim() == 3 and b.dim() == 2:
        return torch.bmm(a, b.expand(a.shape[0], -1, -1))
    if a.dim() == 2 and b.dim() == 3:
        return torch.bmm(a.expand(b.shape[0], -1, -1), b)
    return None


def _int1(v) -> Optional[int]:
    if isinstance(v, int):
        return v
    if isinstance(v, (tuple, list)) and len(v) == 1 and isinstance(v[0], int):
        return v[0]
    return None


def _conv1d(x, weight, bias=None, stride=1, padding=0, dilation=1, groups=1) -> Optional[torch.Tensor]:
    stride, padding, dilation = _int1(stride), _int1(padding), _int1(dilation)
    if x.dim() != 3 or groups != 1 or dilation != 1 or stride is None or padding is None:
        return None
    out_ch, k = weight.shape[0], weight.shape[2]
    w = weight.reshape(out_ch, -1)
    if k == 1 and stride == 1 and padding == 0:
        out = _matmul(w, x)
    else:
        cols = F.pad(x, (padding, padding)).unfold(2, k, stride)  # (B, C, T_out, k)
        cols = cols.permute(0, 2, 1, 3).flatten(2)  # (B, T_out, C*k)
        out = _matmul(cols, w.t()).transpose(1, 2)
    return out if bias is None else out + bias[:, None]


def _conv_transpose1d(x, weight, bias=None, stride=1, padding=0, output_padding=0, groups=1,
                      dilation=1) -> Optional[torch.Tensor]:
    stride, padding = _int1(stride), _int1(padding)
    if x.dim() != 3 or groups != 1 or _int1(dilation) != 1 or _int1(output_padding) != 0 or stride is None \
            or padding is None:
        return None
    in_ch, out_ch, k = weight.shape
    b, _, t = x.shape
    y = _matmul(x.transpose(1, 2), weight.reshape(in_ch, -1)).view(b, t, -1, k)
    full = x.new_zeros((b, out_ch, (t - 1) * stride + k))
    for j in range(k):
        full[:, :, j:j + (t - 1) * stride + 1:stride] += y[..., j].transpose(1, 2)
    out = full[:, :, padding:full.shape[-1] - padding]
    return out if bias is None else out + bias[:, None]


@torch.inference_mode()
def sample_chunks_batched(policy, obs_batch, generators: Sequence[torch.Generator]) -> np.ndarray:
    """(B, H, action_dim) chunks: row i equals `policy.predict_chunk(obs_batch[i], generator=generators[i])`.

    The same DDIM loop as DiffusionPolicy.predict_chunk (its coefficients, update and stage
    choice), with each row's initial noise drawn from its own generator, the observation encoder
    run per row, and the U-Net run once per DDIM step on the whole batch under
    BatchInvariantMatmuls, at one torch thread (`one_torch_thread`).
    """
    with one_torch_thread():
        return _sample_chunks_batched(policy, obs_batch, generators)


def _sample_chunks_batched(policy, obs_batch, generators: Sequence[torch.Generator]) -> np.ndarray:
    obs_n = policy._prepare_obs(obs_batch)
    if len(generators) != obs_n.shape[0]:
        raise ValueError(f"{len(generators)} generators for a batch of {obs_n.shape[0]}")
    shape = (1, policy.cfg.chunk.horizon, policy._action_dim)
    x = torch.cat([torch.randn(shape, generator=g) for g in generators])
    return denoise_batched(policy, obs_n, x, first_step=0)


def denoise_batched(policy, obs_n: torch.Tensor, x: torch.Tensor, first_step: int) -> np.ndarray:
    """(B, H, action_dim) raw-unit chunks: the policy's DDIM steps first_step.. of its grid run on the normalized
    noisy chunks `x` for the normalized observations `obs_n` (per-row encoder, one batched U-Net call per step
    under BatchInvariantMatmuls). first_step = 0 is sampling from noise; SDEdit starts later (pipeline.eval.sdedit)."""
    batch = obs_n.shape[0]
    features = {name: torch.cat([net.encoder(obs_n[i:i + 1]) for i in range(batch)])
                for name, net in policy.nets.items()}
    coefficients = policy._ddim_coefficients()
    fast = policy.scheduler.config.prediction_type == "epsilon"
    with BatchInvariantMatmuls():
        for i in range(first_step, len(coefficients)):
            coef = coefficients[i]
            name = policy._stage_for_step(i, len(coefficients))
            t = torch.full((batch,), coef[0], dtype=torch.long)
            eps = policy.nets[name].unet(x, t, features[name])
            x = policy._ddim_update(eps, x, coef) if fast else policy.scheduler.step(eps, coef[0], x).prev_sample
    return policy.normalizer.action.unnormalize(x).numpy()


def sample_actions_batched(policy, obs_batch, generators: Sequence[torch.Generator]) -> np.ndarray:
    """(B, n_action_steps, action_dim): row i equals `policy.predict_action(obs_batch[i], generator=generators[i])`."""
    chunk = sample_chunks_batched(policy, obs_batch, generators)
    start = policy.n_obs_steps - 1
    return chunk[:, start:start + policy.cfg.chunk.n_action_steps, :]
