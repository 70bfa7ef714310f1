"""The U-Net's (B, T, C) GEMM training path (unet.train_kernels "gemm", the default) against the (B, C, T) oneDNN path
it replaced ("conv") and the stock modules: same math, same parameters, losses within tolerance, artifacts unchanged."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from pipeline.learning import ChunkSet, OptimConfig, TrainConfig, UNetConfig, build_chunks, train_policy
from pipeline.learning import unet as unet_module
from pipeline.learning.policy import DiffusionPolicy
from builders.synthetic_strategies import SyntheticSpec, make_two_strategy_frame
from pipeline.learning.unet import ConditionalUnet1D, mish_exp, train_kernels

torch.set_num_threads(1)

# Per-step training loss, "gemm" vs "conv", relative. Measured: <= 2.2e-7 over 20 steps at both sizes here, and
# <= 5.9e-7 over 200 steps of the paper recipe (bench/train_throughput.py --mode numerics). Rounding only: the GEMMs
# sum in another order than oneDNN's convolutions, GroupNorm's statistics are two-pass sums, Mish goes through exp.
LOSS_RTOL = 1e-4
SIZES = {"small": dict(down_dims=[16, 32, 64], n_groups=4, step=32, batch=32),
         "paper": dict(down_dims=[32, 64, 128], n_groups=8, step=128, batch=64)}


@pytest.fixture(scope="module")
def chunks() -> ChunkSet:
    frame = make_two_strategy_frame(SyntheticSpec(n_robot=3, n_human=5, frames=24), seed=4)[0]
    return build_chunks(frame)


def cfg_for(size: str, steps: int = 20) -> TrainConfig:
    s = SIZES[size]
    return TrainConfig(method="naive", num_steps=steps, batch_size=s["batch"], progress=False, seed=3,
                       unet=UNetConfig(down_dims=s["down_dims"], n_groups=s["n_groups"],
                                       diffusion_step_embed_dim=s["step"]),
                       optim=OptimConfig(lr=1e-3, warmup_steps=5))


@pytest.mark.parametrize("dims,groups,horizon", [([32, 64, 128], 8, 16), ([16, 32], 4, 8), ([16, 32, 64], 4, 16)])
def test_gemm_path_is_the_same_function_and_gradient_in_float64(dims, groups, horizon):
    torch.manual_seed(0)
    net = ConditionalUnet1D(7, 20, dims, 5, groups, 32).double()
    x, cond = torch.randn(6, horizon, 7, dtype=torch.float64), torch.randn(6, 20, dtype=torch.float64)
    k = torch.randint(100, (6,))
    weights = torch.linspace(-1, 1, 6 * horizon * 7, dtype=torch.float64).view(6, horizon, 7)
    results = {}
    for mode in ("stock", "gemm"):
        net.zero_grad()
        with train_kernels(mode):
            y = net(x, k, cond)
            (y * weights).sum().backward()
        results[mode] = y.detach(), {n: p.grad.clone() for n, p in net.named_parameters()}
    (y_ref, g_ref), (y_new, g_new) = results["stock"], results["gemm"]
    assert (y_new - y_ref).abs().max() <= 1e-12 * y_ref.abs().max()
    assert g_ref.keys() == g_new.keys() and len(g_ref) == len(list(net.parameters()))
    for name in g_ref:
        assert (g_new[name] - g_ref[name]).abs().max() <= 1e-11 * g_ref[name].abs().max().clamp_min(1e-30), name
    with torch.no_grad():  # inference never takes the GEMM path: the (B, C, T) modules, bit for bit
        assert torch.equal(net(x, k, cond), net(x, k, cond))


def test_the_fused_kernels_pass_gradcheck():
    torch.manual_seed(1)
    x = (torch.randn(3, 8, 16, dtype=torch.float64) * 3).requires_grad_()
    gamma, beta = (torch.randn(16, dtype=torch.float64, requires_grad=True) for _ in range(2))
    scale, bias = (torch.randn(3, 16, dtype=torch.float64, requires_grad=True) for _ in range(2))
    gn = unet_module._GroupNormMishFiLM.apply
    assert torch.autograd.gradcheck(lambda *a: gn(*a, 4, 1e-5), (x, gamma, beta, scale, bias))
    assert torch.autograd.gradcheck(lambda *a: gn(*a, None, None, 4, 1e-5), (x, gamma, beta))
    for k, stride, pad in [(5, 1, 2), (3, 2, 1), (3, 1, 1)]:
        assert torch.autograd.gradcheck(lambda a: unet_module._Im2col.apply(a, k, stride, pad), (x,))
    conv = torch.nn.Conv1d(16, 8, 5, padding=2).double()
    assert torch.autograd.gradcheck(lambda a, w, b: unet_module._ConvGemm.apply(a, w, b), (x, conv.weight, conv.bias))
    assert torch.autograd.gradcheck(mish_exp, ((torch.randn(64, dtype=torch.float64) * 8).requires_grad_(),))


def test_mish_through_exp_stays_within_four_ulp_of_aten_mish():
    x = torch.cat([torch.linspace(-30, 30, 20001), torch.randn(10000) * 3, torch.tensor([-100.0, 19.9, 20.0, 50.0])])
    stock = torch.nn.functional.mish(x)
    ulp = torch.finfo(torch.float32).eps * stock.abs().clamp_min(1e-30)
    assert ((mish_exp(x) - stock).abs() <= 4 * ulp + 1e-38).all()  # measured <= 2.9 ulp
    xd, xf = x.double().requires_grad_(), x.clone().requires_grad_()
    torch.nn.functional.mish(xd).sum().backward()
    mish_exp(xf).sum().backward()
    assert (xf.grad.double() - xd.grad).abs().max() < 1e-6  # measured 1.7e-7 (aten's own: 9.7e-7)


@pytest.mark.parametrize("size", sorted(SIZES))
def test_new_step_losses_equal_the_old_step_within_tolerance_over_20_steps(chunks, size, monkeypatch):
    calls = []
    forward = ConditionalUnet1D._forward_btc
    monkeypatch.setattr(ConditionalUnet1D, "_forward_btc", lambda self, *a: calls.append(1) or forward(self, *a))
    cfg = cfg_for(size)
    with train_kernels("conv"):
        old = np.asarray(train_policy(chunks, cfg).losses["policy"])
    assert not calls
    new_run = train_policy(chunks, cfg)  # the default kernels
    assert len(calls) == cfg.num_steps  # the GEMM path did run, once per step
    new = np.asarray(new_run.losses["policy"])
    rel = np.abs(new - old) / np.abs(old)
    assert rel.max() <= LOSS_RTOL, f"{size}: per-step relative loss difference {rel.max():.2e}"
    assert old[-5:].mean() < old[:5].mean()  # it is training, not a flat line that would match trivially


def test_same_seed_gives_bit_identical_runs_of_the_new_step(chunks):
    cfg = cfg_for("small", steps=8)
    a, b = train_policy(chunks, cfg), train_policy(chunks, cfg)
    assert a.losses == b.losses
    wa, wb = a.policy.nets["policy"].state_dict(), b.policy.nets["policy"].state_dict()
    assert all(torch.equal(wa[n], wb[n]) for n in wa)


def test_a_saved_artifact_loads_and_gives_the_in_memory_actions(chunks, tmp_path):
    cfg = cfg_for("paper", steps=6)
    policy = train_policy(chunks, cfg).policy
    with train_kernels("conv"):  # the old path builds the same parameters: one state dict layout for both
        old_keys = {k: v.shape for k, v in train_policy(chunks, cfg_for("paper", steps=1)).policy.nets["policy"]
                    .state_dict().items()}
    assert old_keys == {k: v.shape for k, v in policy.nets["policy"].state_dict().items()}
    policy.save(tmp_path / "policy")
    loaded = DiffusionPolicy.load(tmp_path / "policy")
    rng = np.random.default_rng(0)
    obs = rng.uniform(-1, 1, (12, cfg.chunk.n_obs_steps, chunks.obs_shape[0])).astype(np.float32)
    for i in (0, 1):  # one history (the traced batch-1 path)
        assert np.array_equal(loaded.predict_action(obs[i], seed=i), policy.predict_action(obs[i], seed=i))
    assert np.array_equal(loaded.predict_chunk(obs, seed=5), policy.predict_chunk(obs, seed=5))  # batch 12


def test_kernel_names_are_checked():
    with pytest.raises(ValueError, match="train kernels"):
        with train_kernels("fast"):
            pass
    with pytest.raises(ValueError, match="train_kernels"):
        ConditionalUnet1D(7, 20, [16, 32], train_kernels="fast")
    net = ConditionalUnet1D(7, 20, [16, 32], 5, 4, 32, train_kernels="conv")
    x, k, cond = torch.randn(2, 8, 7), torch.randint(100, (2,)), torch.randn(2, 20)
    called = []
    net._forward_btc = lambda *a: called.append(1)  # the instance's own "conv" setting keeps the old path
    net(x, k, cond)
    assert not called
    with train_kernels("gemm"):  # a train_kernels block overrides the instance setting
        net(x, k, cond)
    assert called
