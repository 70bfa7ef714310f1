"""The fast training step (train_policy / train_step) against a plain PyTorch loop written out here: same draws,
same losses within a stated tolerance, and the same outputs for the same seed."""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pytest
import torch

from pipeline.learning import (ChunkSet, OptimConfig, TrainConfig, UNetConfig, build_chunks, make_train_scheduler,
                               noise_chunks, train_policy)
from pipeline.learning.normalizer import ChunkNormalizer
from pipeline.learning.policy import DenoiserNet
from builders.synthetic_strategies import SyntheticSpec, make_two_strategy_frame
from pipeline.learning.training import _draw_samples, build_stages
from pipeline.learning.unet import reference_kernels
from training_helpers import TrainingStopped, stopping_after_checkpoint

torch.set_num_threads(1)

# Per-step loss of train_policy vs the plain loop, relative (measured: <= 2.2e-7 over 20 steps). They differ in
# rounding only: the U-Net's GEMM training kernels vs stock nn.Conv1d / GroupNorm / aten::mish (tests/test_unet_gemm.py),
# fused vs per-parameter AdamW, foreach gradient norms.
LOSS_RTOL = 1e-5
# bf16 autocast of the forward vs fp32, relative per-step loss over the first steps (measured: <= 3.3e-4).
BF16_LOSS_RTOL = 5e-3


@pytest.fixture(scope="module")
def chunks() -> ChunkSet:
    frame = make_two_strategy_frame(SyntheticSpec(n_robot=3, n_human=5, frames=24), seed=4)[0]
    return build_chunks(frame)


def small_cfg(method: str = "naive", steps: int = 6, **kw) -> TrainConfig:
    return TrainConfig(method=method, num_steps=steps, batch_size=32, progress=False, seed=7,
                       unet=UNetConfig(down_dims=[16, 32, 64], n_groups=4, diffusion_step_embed_dim=32),
                       optim=OptimConfig(lr=1e-3, warmup_steps=2), **kw)


def plain_draw(is_robot: torch.Tensor, kstar, cfg: TrainConfig, generator: torch.Generator):
    """The batch sampler as first written: index lists and pair weights recomputed on every draw."""
    K, batch = cfg.diffusion.num_train_timesteps, cfg.batch_size

    def draw(n, ks, size):
        if ks is None or cfg.kstar_sampling == "masked":
            return torch.randint(n, (size,), generator=generator), torch.randint(K, (size,), generator=generator)
        idx = torch.multinomial((K - ks).clamp_min(0).double(), size, replacement=True, generator=generator)
        low = ks[idx]
        u = torch.rand(size, generator=generator, dtype=torch.float64)
        return idx, (low + (u * (K - low)).long()).clamp_max(K - 1)

    robot, human = torch.nonzero(is_robot).flatten(), torch.nonzero(~is_robot).flatten()
    if cfg.robot_fraction is None or len(robot) == 0 or len(human) == 0:
        return draw(len(is_robot), kstar, batch)
    h_ks = None if kstar is None else kstar[human]
    if h_ks is not None and cfg.kstar_sampling == "valid_pairs" and int((K - h_ks).clamp_min(0).sum()) == 0:
        r_idx, r_k = draw(len(robot), None, batch)
        return robot[r_idx], r_k
    n_robot = min(max(int(round(batch * cfg.robot_fraction)), 1), batch - 1)
    r_idx, r_k = draw(len(robot), None, n_robot)
    h_idx, h_k = draw(len(human), h_ks, batch - n_robot)
    return torch.cat([robot[r_idx], human[h_idx]]), torch.cat([r_k, h_k])


def plain_loop(chunks: ChunkSet, cfg: TrainConfig, kstar=None, *, fit_on: ChunkSet | None = None
               ) -> tuple[list[float], dict]:
    """A textbook loop for one denoiser: stock kernels, per-parameter AdamW and EMA, masked mean written out.
    The normalizer is fitted on `fit_on` (default: the training chunks)."""
    fit_on = chunks if fit_on is None else fit_on
    norm = ChunkNormalizer.fit(fit_on.obs, fit_on.actions)
    obs, act = norm.normalize_obs(chunks.obs), norm.action.normalize(chunks.actions)
    torch.manual_seed(cfg.seed)
    generator = torch.Generator().manual_seed(cfg.seed)
    net = DenoiserNet(chunks.obs_shape, chunks.action_dim, cfg)
    ema = {n: p.detach().clone() for n, p in net.named_parameters()}
    opt = torch.optim.AdamW(net.parameters(), lr=cfg.optim.lr, betas=tuple(cfg.optim.betas),
                            weight_decay=cfg.optim.weight_decay, foreach=False)
    sched = make_train_scheduler(cfg.diffusion)
    ks = None if kstar is None else torch.where(chunks.is_robot, 0, torch.as_tensor(kstar, dtype=torch.long))
    losses = []
    with reference_kernels():
        for step in range(cfg.num_steps):
            warm = cfg.optim.warmup_steps
            lr = cfg.optim.lr * (step + 1) / warm if step < warm else cfg.optim.lr * 0.5 * (
                1 + math.cos(math.pi * min(step - warm, cfg.num_steps - warm) / max(cfg.num_steps - warm, 1)))
            idx, k = plain_draw(chunks.is_robot, ks, cfg, generator)
            eps = torch.randn(act[idx].shape, generator=generator)
            pred = net(noise_chunks(sched, act[idx], k, eps), k, obs[idx])
            per_sample = ((pred - eps) ** 2).mean(dim=(1, 2))
            w = torch.ones_like(per_sample) if ks is None else (k >= ks[idx]).float()
            loss = (per_sample * w).sum() / w.sum().clamp_min(1.0)
            for g in opt.param_groups:
                g["lr"] = lr
            opt.zero_grad()
            loss.backward()
            torch.nn.utils.clip_grad_norm_(net.parameters(), cfg.optim.grad_clip_norm, foreach=False)
            opt.step()
            d = min(cfg.optim.ema_max_decay, 1 - (1 + step + 1) ** -cfg.optim.ema_power)
            with torch.no_grad():
                for n, p in net.named_parameters():
                    ema[n].mul_(d).add_(p, alpha=1 - d)
            losses.append(float(loss.detach()))
    return losses, ema


def assert_close_losses(fast: list[float], plain: list[float], rtol: float) -> None:
    rel = np.abs(np.asarray(fast) - np.asarray(plain)) / np.abs(np.asarray(plain))
    assert rel.max() <= rtol, f"per-step relative loss difference {rel.max():.2e} > {rtol:.0e}: {rel}"


@pytest.mark.parametrize("method", ["robot_only", "naive"])
def test_losses_match_the_plain_loop(chunks, method):
    cfg = small_cfg(method)
    run = train_policy(chunks, cfg)
    # robot_only trains on the robot chunks with the normalizer of all of the task's chunks (build_stages)
    plain, ema = plain_loop(chunks if method == "naive" else chunks.robot(), cfg, fit_on=chunks)
    assert_close_losses(run.losses["policy"], plain, LOSS_RTOL)
    fast_ema = dict(run.policy.nets["policy"].named_parameters())
    worst = max(float((fast_ema[n] - e).abs().max()) for n, e in ema.items())
    assert worst < 1e-4, f"EMA weights differ by {worst:.2e}"


def test_xdiffusion_losses_and_pair_draws_match_the_plain_loop(chunks):
    rng = np.random.default_rng(0)
    kstar = np.where(chunks.is_robot.numpy(), 0, rng.integers(0, 101, len(chunks)))
    kstar[np.flatnonzero(~chunks.is_robot.numpy())[:3]] = 100  # some chunks never usable
    cfg = small_cfg("xdiffusion")
    run = train_policy(chunks, cfg, kstar=kstar)
    plain, _ = plain_loop(chunks, cfg, kstar=kstar)
    assert_close_losses(run.losses["policy"], plain, LOSS_RTOL)
    # The cached sampler draws exactly what the per-draw code draws, in every sampling mode.
    stages, _, _ = build_stages(chunks, cfg, kstar)
    ks = stages[0].kstar
    for mode, fraction in [("valid_pairs", 0.5), ("valid_pairs", None), ("masked", 0.5), ("masked", None)]:
        cfg.kstar_sampling, cfg.robot_fraction = mode, fraction
        g1, g2 = torch.Generator().manual_seed(3), torch.Generator().manual_seed(3)
        for _ in range(3):
            a, b = _draw_samples(stages[0], cfg, 100, g1), plain_draw(chunks.is_robot, ks, cfg, g2)
            assert torch.equal(a[0], b[0]) and torch.equal(a[1], b[1]), (mode, fraction)


def test_kstar_by_feasibility_ablations_set_kstar_from_the_replay_verdicts(chunks):
    """drop_infeasible: an infeasible demo's chunks never train (k* = K); feasible_at_every_k: a feasible demo's chunks
    train at every k (k* = 0); robot chunks and the other demos keep the classifier's k*."""
    human_demos = sorted(set(chunks.demos("human")))
    feasible = human_demos[:2]
    kstar = np.where(chunks.is_robot.numpy(), 0, 40)
    is_feasible = np.isin(chunks.demo, feasible) & ~chunks.is_robot.numpy()
    is_infeasible = ~chunks.is_robot.numpy() & ~is_feasible
    assert is_feasible.any() and is_infeasible.any()
    for mode, expect_feasible, expect_infeasible in [("drop_infeasible", 40, 100), ("feasible_at_every_k", 0, 40)]:
        cfg = small_cfg("xdiffusion", kstar_by_feasibility=mode)
        ks = build_stages(chunks, cfg, kstar, feasible)[0][0].kstar.numpy()
        assert (ks[is_feasible] == expect_feasible).all() and (ks[is_infeasible] == expect_infeasible).all(), mode
        assert (ks[chunks.is_robot.numpy()] == 0).all()
        with pytest.raises(ValueError, match="needs feasible_demos"):
            build_stages(chunks, cfg, kstar)
    with pytest.raises(ValueError, match="unknown kstar_by_feasibility"):
        small_cfg("xdiffusion", kstar_by_feasibility="oracle").validate()


def test_same_seed_same_outputs_and_another_seed_differs(chunks):
    cfg = small_cfg("naive", steps=4)
    a, b = train_policy(chunks, cfg), train_policy(chunks, cfg)
    assert a.losses == b.losses
    wa, wb = a.policy.nets["policy"].state_dict(), b.policy.nets["policy"].state_dict()
    assert all(torch.equal(wa[n], wb[n]) for n in wa)
    cfg.seed = 8
    assert train_policy(chunks, cfg).losses != a.losses


def test_bf16_losses_stay_near_fp32(chunks):
    cfg = small_cfg("naive", steps=4)
    fp32 = train_policy(chunks, cfg).losses["policy"]
    cfg.precision = "bf16"
    bf16 = train_policy(chunks, cfg).losses["policy"]
    assert fp32 != bf16  # bf16 does change the arithmetic
    assert_close_losses(bf16, fp32, BF16_LOSS_RTOL)


def test_fast_mish_equals_stock_mish_within_two_ulp():
    from pipeline.learning.unet import Mish

    x = torch.cat([torch.linspace(-30, 30, 20001), torch.randn(10000) * 3])
    with torch.enable_grad():
        fast = Mish()(x)
    stock = torch.nn.functional.mish(x)
    ulp = torch.finfo(torch.float32).eps * stock.abs().clamp_min(1e-30)
    assert ((fast - stock).abs() <= 2 * ulp + 1e-38).all()
    with torch.no_grad():  # inference: the stock kernel itself
        assert torch.equal(Mish()(x), stock)


def test_snapshots_leave_the_run_unchanged_and_the_last_equals_the_final_policy(chunks):
    cfg = small_cfg("naive", steps=4)
    plain, snap = train_policy(chunks, cfg), train_policy(chunks, cfg, snapshot_steps=[2, 4])
    assert plain.losses == snap.losses and sorted(snap.snapshots) == [2, 4]
    final = plain.policy.nets["policy"].state_dict()
    last, early = snap.snapshots[4].nets["policy"].state_dict(), snap.snapshots[2].nets["policy"].state_dict()
    assert all(torch.equal(final[n], last[n]) for n in final)
    assert not all(torch.equal(final[n], early[n]) for n in final)  # the step-2 copy was not overwritten later
    with pytest.raises(ValueError, match="snapshot_steps"):
        train_policy(chunks, cfg, snapshot_steps=[5])


def test_a_curve_stopped_part_way_resumes_with_the_snapshots_it_had_taken(chunks, tmp_path, monkeypatch):
    """A checkpoint holds the snapshots taken so far: the resumed run returns every snapshot of an uninterrupted
    one, bit for bit. A checkpoint without a snapshot the run should already hold is refused."""
    from pipeline.errors import DataError
    from pipeline.learning import training

    cfg = small_cfg("naive", steps=6, checkpoint_every=2)
    reference = train_policy(chunks, cfg, snapshot_steps=[1, 3, 6])
    with pytest.raises(TrainingStopped), stopping_after_checkpoint(monkeypatch, 4):
        train_policy(chunks, cfg, snapshot_steps=[1, 3, 6], checkpoint_path=tmp_path / "curve.pt")
    assert sorted(training.load_checkpoint(tmp_path / "curve.pt")["snapshots"]) == [1, 3]
    resumed = train_policy(chunks, cfg, snapshot_steps=[1, 3, 6], resume_from=tmp_path / "curve.pt")
    assert sorted(resumed.snapshots) == [1, 3, 6] and resumed.losses == reference.losses
    for step in (1, 3, 6):
        want, got = reference.snapshots[step].nets["policy"].state_dict(), resumed.snapshots[step].nets["policy"]
        assert all(torch.equal(want[n], got.state_dict()[n]) for n in want), step
    with pytest.raises(DataError, match="no snapshot at step 2"):
        train_policy(chunks, cfg, snapshot_steps=[2, 6], resume_from=tmp_path / "curve.pt")
