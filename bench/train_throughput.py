"""Training samples per second of the Diffusion Policy step (forward, backward, AdamW, clip, EMA), as ratios in one
run. Defaults: the `paper` preset's policy recipe (its dims, batch, lr).

    PYTHONPATH=$PWD .venv/bin/python bench/train_throughput.py --threads 1            # step mode
    ... --mode profile    # torch.profiler of the step by op (FLOPs, GF/s, share) for the new and the old kernels
    ... --mode numerics --steps 200   # per-step losses of the new step vs the old one from the same seed
    ... --batch 256 --threads 2
    ... --mode procs      # 2 processes x 1 thread vs 1 process x 2 threads (aggregate samples/s of train_policy)
    ... --mode flops      # FLOPs per sample; the step's GFLOP/s vs a big matmul's; the convolutions' share
    ... --mode compile    # torch.compile of the forward + loss: compile seconds and samples/s vs eager
    ... --mode curves --steps 500   # loss curves, fp32 vs bf16, same seed (numerics, not speed)

Step mode interleaves, `--reps` times, in ABBA order (`--variants`):
  gemm       the library's train_step with the U-Net's default training kernels (unet.train_kernels "gemm": the
             whole net in (B, T, C), every convolution one GEMM, GroupNorm + Mish + FiLM one autograd node);
  conv       the same step with the kernels before that ("conv": oneDNN convolutions in (B, C, T), composed Mish);
  reference  the same step on Diffusion Policy's ConditionalUnet1D as real-stanford/diffusion_policy writes it
             (bench/_reference_unet.py: stock nn.Conv1d / GroupNorm / Mish) at equal dims;
  plain      a plain PyTorch loop (stock kernels via unet.reference_kernels(), unfused AdamW, EMA parameter by
             parameter in Python, per-step uniform draws);
  bf16       train_step under bf16 autocast (the "conv" path).
and, between the variants of every rep, a 2048^3 fp32 matmul (the same run's peak). A rate is batch / median step
time after `--warmup` steps, per wall second and per CPU second of this process; printed: the median over reps, the
median of the per-rep ratios to `conv` (the cores are shared with other processes, so only same-run ratios mean
anything), and each variant's useful FLOP rate (the stock net's FLOPs per sample, forward + backward) as a share of
the matmul peak. The host (CPU model, vector extensions, load average) is printed first.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import platform
import statistics
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))  # the test data builders
sys.path.insert(0, str(Path(__file__).resolve().parent))

import torch  # noqa: E402

from pipeline.config import load_config  # noqa: E402
from pipeline.learning import TrainConfig, train_policy  # noqa: E402
from builders.strategy_studies import make_study_data  # noqa: E402
from pipeline.learning.noise import make_train_scheduler, noise_chunks  # noqa: E402
from pipeline.learning.normalizer import ChunkNormalizer  # noqa: E402
from pipeline.learning.policy import DenoiserNet  # noqa: E402
from pipeline.learning.training import build_stages, lr_at, masked_denoising_loss, train_step  # noqa: E402
from pipeline.learning.ema import EMA  # noqa: E402
from pipeline.learning.unet import reference_kernels, train_kernels  # noqa: E402

from _reference_unet import ReferenceConditionalUnet1D  # noqa: E402


def make_cfg(args, precision: str = "fp32", steps: int = 0) -> TrainConfig:
    cfg = load_config("paper").policy
    cfg.method, cfg.progress, cfg.precision = "naive", False, precision
    cfg.num_steps = steps or (args.warmup + args.steps)
    if args.batch:
        cfg.batch_size = args.batch
    if args.dims:
        cfg.unet.down_dims = [int(d) for d in args.dims.split(",")]
    return cfg


def plain_loop_step_seconds(chunks, cfg: TrainConfig) -> tuple[list[float], list[float]]:
    """The simple baseline: what a first PyTorch training loop for this net looks like. (wall, CPU) per step."""
    torch.manual_seed(0)
    norm = ChunkNormalizer.fit(chunks.obs, chunks.actions)
    obs, act = norm.normalize_obs(chunks.obs), norm.action.normalize(chunks.actions)
    net = DenoiserNet(chunks.obs_shape, chunks.action_dim, cfg)
    ema = [p.detach().clone() for p in net.parameters()]
    opt = torch.optim.AdamW(net.parameters(), lr=cfg.optim.lr, betas=tuple(cfg.optim.betas),
                            weight_decay=cfg.optim.weight_decay, foreach=False)
    sched = make_train_scheduler(cfg.diffusion)
    K, times, cpu_times = cfg.diffusion.num_train_timesteps, [], []
    with reference_kernels():
        for _ in range(cfg.num_steps):
            tic, cpu_tic = time.perf_counter(), time.process_time()
            idx = torch.randint(len(chunks), (cfg.batch_size,))
            k = torch.randint(K, (cfg.batch_size,))
            eps = torch.randn(act[idx].shape)
            loss = (net(noise_chunks(sched, act[idx], k, eps), k, obs[idx]) - eps).square().mean()
            opt.zero_grad()
            loss.backward()
            torch.nn.utils.clip_grad_norm_(net.parameters(), cfg.optim.grad_clip_norm, foreach=False)
            opt.step()
            with torch.no_grad():
                for e, p in zip(ema, net.parameters()):
                    e.mul_(0.999).add_(p, alpha=0.001)
            times.append(time.perf_counter() - tic)
            cpu_times.append(time.process_time() - cpu_tic)
    return times, cpu_times


def rate(cfg: TrainConfig, times: list[float], warmup: int) -> float:
    return cfg.batch_size / statistics.median(times[warmup:])


def host_line() -> str:
    """CPU model, the vector extensions that matter here, torch version and threads, load average."""
    model, flags = platform.processor() or "?", set()
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True, check=False).stdout
        for line in out.splitlines():
            if line.startswith("Model name:"):
                model = line.split(":", 1)[1].strip()
            if line.startswith("Flags:"):
                flags = set(line.split(":", 1)[1].split())
    except OSError:
        pass
    ext = [f for f in ("avx2", "fma", "avx512f", "avx512_bf16", "amx_bf16") if f in flags] or ["?"]
    load = " ".join(f"{v:.1f}" for v in os.getloadavg())
    return (f"host: {model}, {os.cpu_count()} cores, {'+'.join(ext)}; torch {torch.__version__}, "
            f"{torch.get_num_threads()} thread(s); load average {load} (cores shared with other processes)")


def stock_flops_per_sample(chunks, cfg: TrainConfig) -> float:
    """FLOPs per sample of forward + backward of the stock (B, C, T) net (convolutions and matmuls), the useful work
    every variant does (the GEMM path's upsampling does 1.5x its share, counted here once)."""
    from torch.utils.flop_counter import FlopCounterMode  # a profiling tool, imported where it is used

    stages, _, _ = build_stages(chunks, cfg)
    s = stages[0]
    k = torch.randint(cfg.diffusion.num_train_timesteps, (cfg.batch_size,))
    counter = FlopCounterMode(display=False)
    with counter, train_kernels("conv"):
        pred = s.net(s.actions[:cfg.batch_size], k, s.obs[:cfg.batch_size])
        masked_denoising_loss(pred, s.actions[:cfg.batch_size], k, None)[0].backward()
    return counter.get_total_flops() / cfg.batch_size


def reference_stage(stage, cfg: TrainConfig, chunks):
    """The stage with its U-Net swapped for Diffusion Policy's as written upstream (equal dims), and a fresh fused
    AdamW and EMA over the new parameters: the same train_step, another network."""
    torch.manual_seed(cfg.seed)
    stage.net.unet = ReferenceConditionalUnet1D(chunks.action_dim, stage.net.encoder.output_dim,
                                                cfg.unet.diffusion_step_embed_dim, list(cfg.unet.down_dims),
                                                cfg.unet.kernel_size, cfg.unet.n_groups)
    stage.optimizer = torch.optim.AdamW(stage.net.parameters(), lr=cfg.optim.lr, betas=tuple(cfg.optim.betas),
                                        weight_decay=cfg.optim.weight_decay, fused=True)
    stage.ema = EMA(stage.net, power=cfg.optim.ema_power, max_decay=cfg.optim.ema_max_decay)
    return stage


def variant_step_seconds(chunks, cfg: TrainConfig, variant: str) -> tuple[list[float], list[float]]:
    """(wall, CPU) seconds of each of cfg.num_steps train_step calls of one variant, on a freshly built stage."""
    if variant == "plain":
        return plain_loop_step_seconds(chunks, cfg)
    stages, _, gen = build_stages(chunks, cfg)
    s, sched = stages[0], make_train_scheduler(cfg.diffusion)
    if variant == "reference":
        reference_stage(s, cfg, chunks)
    kernels = "gemm" if variant == "gemm" else "conv"
    wall, cpu = [], []
    with train_kernels(kernels):
        for step in range(cfg.num_steps):
            tic, cpu_tic = time.perf_counter(), time.process_time()
            train_step(s, cfg, sched, lr_at(step, cfg), gen)
            wall.append(time.perf_counter() - tic)
            cpu.append(time.process_time() - cpu_tic)
    return wall, cpu


VARIANT_LABELS = {
    "gemm": "new step: U-Net GEMM kernels, (B, T, C)",
    "conv": "old step: oneDNN conv1d, (B, C, T)",
    "reference": "Diffusion Policy ConditionalUnet1D (upstream form), same step",
    "plain": "plain loop (stock kernels, unfused AdamW, python EMA)",
    "bf16": "old step under bf16 autocast",
}


def step_mode(args, chunks) -> None:
    names = [v for v in args.variants.split(",") if v]
    unknown = sorted(set(names) - set(VARIANT_LABELS))
    if unknown:
        raise SystemExit(f"unknown variants {unknown}; known: {sorted(VARIANT_LABELS)}")
    print(host_line())
    wall: dict[str, list[float]] = {n: [] for n in names}
    cpu: dict[str, list[float]] = {n: [] for n in names}
    peak_wall, peak_cpu = [], []
    for rep in range(args.reps):
        for name in (names if rep % 2 == 0 else names[::-1]):  # ABBA order: drifting load hits both sides
            cfg = make_cfg(args, "bf16" if name == "bf16" else "fp32")
            w, c = variant_step_seconds(chunks, cfg, name)
            wall[name].append(rate(cfg, w, args.warmup))
            cpu[name].append(rate(cfg, c, args.warmup))
            pw, pc = matmul_gflops_wall_cpu(torch.float32)
            peak_wall.append(pw)
            peak_cpu.append(pc)
    cfg = make_cfg(args)
    flops = stock_flops_per_sample(chunks, cfg)
    pw, pc = statistics.median(peak_wall), statistics.median(peak_cpu)
    print(f"dims={cfg.unet.down_dims} batch={cfg.batch_size} threads={torch.get_num_threads()} steps={args.steps} "
          f"(median after {args.warmup}) reps={args.reps}; {flops / 1e6:.1f} MFLOP per sample (forward + backward)")
    print(f"  fp32 2048^3 matmul, same run: {pw:.0f} GFLOP/s per wall second | {pc:.0f} per CPU second "
          f"(median of {len(peak_wall)}, one between every two variants)")
    print(f"  {'variant':62s} samples/s wall | CPU   vs conv wall | CPU   share of the matmul peak wall | CPU")
    base = "conv" if "conv" in names else names[0]
    for name in names:
        mw, mc = statistics.median(wall[name]), statistics.median(cpu[name])
        rw = statistics.median([a / b for a, b in zip(wall[name], wall[base])])
        rc = statistics.median([a / b for a, b in zip(cpu[name], cpu[base])])
        print(f"  {VARIANT_LABELS[name]:62s} {mw:6.0f} | {mc:6.0f}   {rw:5.2f}x | {rc:5.2f}x   "
              f"{100 * mw * flops / 1e9 / pw:5.1f}% | {100 * mc * flops / 1e9 / pc:5.1f}%")
        print(f"  {'':62s} per rep wall {' '.join(f'{v:.0f}' for v in wall[name])}; "
              f"CPU {' '.join(f'{v:.0f}' for v in cpu[name])}")


def matmul_gflops_wall_cpu(dtype: torch.dtype, n: int = 2048, reps: int = 5) -> tuple[float, float]:
    """A big matmul's rate, best of `reps`, per wall and per CPU second."""
    a, b = torch.randn(n, n).to(dtype), torch.randn(n, n).to(dtype)
    a @ b
    wall, cpu = [], []
    for _ in range(reps):
        tic, cpu_tic = time.perf_counter(), time.process_time()
        a @ b
        wall.append(time.perf_counter() - tic)
        cpu.append(time.process_time() - cpu_tic)
    return 2 * n ** 3 / min(wall) / 1e9, 2 * n ** 3 / max(min(cpu), 1e-9) / 1e9


def profile_mode(args, chunks) -> None:
    """torch.profiler of `--steps` train_step calls per kernel set (after `--warmup`): the top ops by self CPU time
    with their calls and FLOPs per step (the profiler counts the FLOPs of matmuls; the oneDNN convolutions' FLOPs
    come from the FLOP counter's totals), grouped into kinds, and the same run's matmul peak."""
    from torch.profiler import ProfilerActivity, profile  # a profiling tool, imported where it is used

    print(host_line())
    cfg = make_cfg(args)
    flops = stock_flops_per_sample(chunks, cfg) * cfg.batch_size
    kinds = {
        "GEMM / convolution": ("aten::mm", "aten::addmm", "aten::mkldnn_convolution", "aten::convolution_backward",
                               "aten::bmm", "aten::slow_conv_transpose2d", "aten::_slow_conv2d_forward",
                               "aten::_slow_conv2d_backward"),
        "GroupNorm + Mish + FiLM (fused node)": ("_GroupNormMishFiLM", "_GroupNormMishFiLMBackward", "_MishExp",
                                                 "_MishExpBackward"),
        "GroupNorm (native)": ("aten::native_group_norm", "aten::native_group_norm_backward"),
        "Mish parts (tanh, softplus, exp, ...)": ("aten::tanh", "aten::softplus", "aten::tanh_backward",
                                                   "aten::softplus_backward", "aten::exp", "aten::mish",
                                                   "aten::mish_backward", "aten::clamp", "aten::reciprocal"),
        "windows (im2col) and their backward": ("_Im2col", "_Im2colBackward", "_ConvGemm", "_ConvGemmBackward"),
        "optimizer (fused AdamW, clip, EMA)": ("aten::_fused_adamw_", "aten::linalg_vector_norm", "aten::_foreach_mul_",
                                               "aten::_foreach_add_", "aten::_foreach_norm", "Optimizer.step#AdamW.step"),
    }
    for kernels in [k for k in args.variants.split(",") if k in ("gemm", "conv")] or ["gemm", "conv"]:
        stages, _, gen = build_stages(chunks, cfg)
        s, sched = stages[0], make_train_scheduler(cfg.diffusion)
        with train_kernels(kernels):
            for step in range(args.warmup):
                train_step(s, cfg, sched, lr_at(step, cfg), gen)
            with profile(activities=[ProfilerActivity.CPU], with_flops=True) as prof:
                for step in range(args.steps):
                    train_step(s, cfg, sched, lr_at(step, cfg), gen)
        peak, _ = matmul_gflops_wall_cpu(torch.float32)
        events = list(prof.key_averages())
        total = sum(e.self_cpu_time_total for e in events) / args.steps  # us per step
        print(f"\nkernels={kernels} dims={cfg.unet.down_dims} batch={cfg.batch_size} threads={torch.get_num_threads()} "
              f"{args.steps} profiled steps: {total / 1e3:.1f} ms of self CPU time per step (profiler on), "
              f"{flops / 1e9:.2f} GFLOP per step -> {flops / total / 1e3:.1f} GFLOP/s = "
              f"{100 * flops / total / 1e3 / peak:.0f}% of the same run's fp32 matmul ({peak:.0f} GFLOP/s)")
        print(f"  {'op':44s} {'ms/step':>8s} {'share':>6s} {'calls/step':>10s} {'MFLOP/step':>10s} {'GFLOP/s':>8s}")
        for e in sorted(events, key=lambda e: -e.self_cpu_time_total)[:args.top]:
            t = e.self_cpu_time_total / args.steps
            f = (e.flops or 0) / args.steps
            print(f"  {e.key[:44]:44s} {t / 1e3:8.2f} {100 * t / total:5.1f}% {e.count / args.steps:10.0f} "
                  f"{f / 1e6 if f else float('nan'):10.0f} {f / t / 1e3 if f else float('nan'):8.1f}")
        print("  by kind (self CPU time, the ops' own kernels; the fused nodes' rows hold their Python and dispatch):")
        seen = set()
        for kind, keys in kinds.items():
            t = sum(e.self_cpu_time_total for e in events if e.key in keys) / args.steps
            seen.update(keys)
            print(f"    {kind:44s} {t / 1e3:8.2f} ms {100 * t / total:5.1f}%")
        rest = sum(e.self_cpu_time_total for e in events if e.key not in seen) / args.steps
        print(f"    {'everything else (element-wise, copies, autograd)':44s} {rest / 1e3:8.2f} ms {100 * rest / total:5.1f}%")


def numerics_mode(args, chunks) -> None:
    """Per-step training losses from the same seed, new kernels vs old (and, with `--variants ...,stock`, the stock
    reference): their largest relative difference over `--steps` steps."""
    import numpy as np  # only this mode compares arrays

    cfg = make_cfg(args, steps=args.steps)
    losses = {}
    chosen = [k for k in args.variants.split(",") if k in ("conv", "gemm", "stock")]
    for kernels in chosen if len(chosen) >= 2 else ("conv", "gemm"):
        with train_kernels(kernels):
            losses[kernels] = np.asarray(train_policy(chunks, cfg).losses["policy"])
    print(f"dims={cfg.unet.down_dims} batch={cfg.batch_size} steps={args.steps} seed={cfg.seed} (paper recipe: lr "
          f"{cfg.optim.lr}, warm-up {cfg.optim.warmup_steps}); per-step training loss")
    for a, b in (("gemm", "conv"), ("stock", "conv"), ("gemm", "stock")):
        if a not in losses or b not in losses:
            continue
        rel = np.abs(losses[a] - losses[b]) / np.abs(losses[b])
        print(f"  {a} vs {b}: max relative difference {rel.max():.2e} (step {int(rel.argmax())}), first 20 steps "
              f"{rel[:20].max():.2e}, steps equal to the last bit {int((rel == 0).sum())}/{len(rel)}")
    first = next(iter(losses.values()))
    print(f"  loss: first 10 steps {first[:10].mean():.4f}, last 10 {first[-10:].mean():.4f}")


def _proc_worker(args_tuple) -> float:
    threads, argv = args_tuple
    torch.set_num_threads(threads)
    args = parse(argv)
    chunks, _ = make_study_data()
    cfg = make_cfg(args)
    return rate(cfg, train_policy(chunks, cfg).step_seconds, args.warmup)


def procs_mode(args, argv) -> None:
    """Aggregate samples/s: two train_policy jobs at once, one thread each, vs one job with two threads."""
    ctx = mp.get_context("spawn")
    one, two = [], []
    for _ in range(args.reps):
        with ctx.Pool(1) as pool:
            one.append(sum(pool.map(_proc_worker, [(2, argv)])))
        with ctx.Pool(2) as pool:
            two.append(sum(pool.map(_proc_worker, [(1, argv), (1, argv)])))
    ratios = [b / a for a, b in zip(one, two)]
    cfg = make_cfg(args)
    print(f"dims={cfg.unet.down_dims} batch={cfg.batch_size} reps={args.reps}")
    print(f"  1 process x 2 threads: {statistics.median(one):7.0f} samples/s  per rep {[round(r) for r in one]}")
    print(f"  2 processes x 1 thread: {statistics.median(two):7.0f} samples/s (sum of both jobs)  "
          f"{statistics.median(ratios):.2f}x (per rep {[f'{r:.2f}' for r in ratios]})")


def matmul_gflops(dtype: torch.dtype, n: int = 2048, reps: int = 5) -> float:
    a, b = torch.randn(n, n).to(dtype), torch.randn(n, n).to(dtype)
    a @ b
    times = []
    for _ in range(reps):
        tic = time.perf_counter()
        a @ b
        times.append(time.perf_counter() - tic)
    return 2 * n ** 3 / min(times) / 1e9


def flops_mode(args, chunks) -> None:
    """FLOPs per sample of forward + backward (torch's FLOP counter: matmuls and convolutions), the rate the step
    reaches, a big matmul's rate in the same run, and the convolutions' share of the step's CPU time."""
    from torch.profiler import ProfilerActivity, profile
    from torch.utils.flop_counter import FlopCounterMode

    cfg = make_cfg(args)
    stages, _, gen = build_stages(chunks, cfg)
    s, sched = stages[0], make_train_scheduler(cfg.diffusion)
    K = cfg.diffusion.num_train_timesteps
    k = torch.randint(K, (cfg.batch_size,))
    x, obs = s.actions[:cfg.batch_size], s.obs[:cfg.batch_size]
    counter = FlopCounterMode(display=False)
    with counter:
        pred = s.net(x, k, obs)
        masked_denoising_loss(pred, x, k, None)[0].backward()
    per_sample = counter.get_total_flops() / cfg.batch_size
    conv_per_sample = sum(n for op, n in counter.get_flop_counts()["Global"].items()
                          if "conv" in str(op)) / cfg.batch_size
    for _ in range(args.warmup):
        train_step(s, cfg, sched, lr_at(0, cfg), gen)
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        for _ in range(args.steps):
            train_step(s, cfg, sched, lr_at(0, cfg), gen)
    events = prof.key_averages()
    total = sum(e.self_cpu_time_total for e in events)
    with profile(activities=[ProfilerActivity.CPU]) as plain_prof:
        plain_loop_step_seconds(chunks, make_cfg(args, steps=args.steps))
    plain_total = sum(e.self_cpu_time_total for e in plain_prof.key_averages())
    conv = sum(e.self_cpu_time_total for e in events if e.key in ("aten::mkldnn_convolution",
               "aten::convolution_backward", "aten::slow_conv_transpose2d", "aten::_slow_conv2d_forward",
               "aten::_slow_conv2d_backward"))
    rates, fp32, bf16 = [], [], []
    for _ in range(args.reps):
        fp32.append(matmul_gflops(torch.float32))
        bf16.append(matmul_gflops(torch.bfloat16))
        cfg_run = make_cfg(args)
        rates.append(rate(cfg_run, train_policy(chunks, cfg_run).step_seconds, args.warmup))
    step_gf = per_sample * statistics.median(rates) / 1e9
    print(f"dims={cfg.unet.down_dims} batch={cfg.batch_size} threads={torch.get_num_threads()} reps={args.reps}")
    print(f"  FLOPs per sample (forward + backward): {per_sample / 1e6:.1f} M")
    print(f"  train_policy fp32: {statistics.median(rates):.0f} samples/s = {step_gf:.1f} GFLOP/s")
    print(f"  2048^3 matmul: fp32 {statistics.median(fp32):.0f} GFLOP/s, bf16 {statistics.median(bf16):.0f} GFLOP/s"
          f"  -> the step runs at {100 * step_gf / statistics.median(fp32):.0f}% of the fp32 matmul rate")
    print(f"  profiled CPU time of {args.steps} steps: plain loop {plain_total / 1e6:.2f} s, train_step "
          f"{total / 1e6:.2f} s ({plain_total / total:.2f}x)")
    conv_gf = conv_per_sample * cfg.batch_size * args.steps / (conv / 1e6) / 1e9
    print(f"  convolution kernels (forward + backward): {100 * conv / total:.0f}% of the step's CPU time; "
          f"with everything else free the step would be at most {total / conv:.2f}x faster")
    print(f"  convolutions: {conv_per_sample / 1e6:.1f} M of the FLOPs per sample, {conv_gf:.1f} GFLOP/s while they run"
          f" ({100 * conv_gf / statistics.median(fp32):.0f}% of the fp32 matmul rate); the other "
          f"{100 - 100 * conv / total:.0f}% of the time is element-wise, normalization and optimizer kernels on "
          f"activations of B x C x T = {cfg.batch_size * cfg.unet.down_dims[0] * cfg.chunk.horizon} floats")


def compile_mode(args, chunks) -> None:
    """torch.compile of the net's forward + loss inside the same step (AdamW, clip, EMA eager)."""
    cfg = make_cfg(args)
    stages, _, gen = build_stages(chunks, cfg)
    s, sched = stages[0], make_train_scheduler(cfg.diffusion)
    eager_net = s.net
    compiled = torch.compile(eager_net)
    tic = time.perf_counter()
    s.net = compiled
    train_step(s, cfg, sched, 1e-4, gen)
    train_step(s, cfg, sched, 1e-4, gen)
    compile_s = time.perf_counter() - tic
    eager, comp = [], []
    for _ in range(args.reps):
        for net, out in ((eager_net, eager), (compiled, comp)):
            s.net = net
            times = []
            for _ in range(args.warmup + args.steps):
                tic = time.perf_counter()
                train_step(s, cfg, sched, 1e-4, gen)
                times.append(time.perf_counter() - tic)
            out.append(rate(cfg, times, args.warmup))
    ratios = [b / a for a, b in zip(eager, comp)]
    print(f"dims={cfg.unet.down_dims} batch={cfg.batch_size} threads={torch.get_num_threads()} reps={args.reps}")
    print(f"  compile (first two steps): {compile_s:.0f} s")
    print(f"  eager {statistics.median(eager):.0f} samples/s, compiled {statistics.median(comp):.0f} samples/s: "
          f"{statistics.median(ratios):.2f}x (per rep {[f'{r:.2f}' for r in ratios]})")


def curves_mode(args, chunks) -> None:
    """Training loss of the same seed in fp32 and bf16: means over windows of 50 steps, and their difference."""
    runs = {}
    for p in ("fp32", "bf16"):
        cfg = make_cfg(args, p, steps=args.steps)
        runs[p] = torch.tensor(train_policy(chunks, cfg).losses["policy"])
    window = 50
    cfg = make_cfg(args)
    print(f"dims={cfg.unet.down_dims} batch={cfg.batch_size} steps={args.steps} (paper recipe: lr {cfg.optim.lr}, "
          f"warm-up {cfg.optim.warmup_steps}); mean training loss per {window} steps")
    print("  steps        fp32      bf16   bf16/fp32")
    for start in range(0, args.steps, window):
        a, b = runs["fp32"][start:start + window].mean(), runs["bf16"][start:start + window].mean()
        print(f"  {start:4d}-{start + window - 1:<4d} {a:9.4f} {b:9.4f}   {b / a:8.3f}")
    tail = max(args.steps // 5, 1)
    a, b = runs["fp32"][-tail:].mean(), runs["bf16"][-tail:].mean()
    print(f"  last {tail} steps: fp32 {a:.4f}, bf16 {b:.4f} ({100 * (b / a - 1):+.1f}%)")


def parse(argv):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--mode", choices=("step", "profile", "numerics", "procs", "flops", "compile", "curves"),
                        default="step")
    parser.add_argument("--variants", default="conv,gemm,reference,plain",
                        help=f"step mode: any of {','.join(VARIANT_LABELS)}; profile mode: gemm,conv; "
                        "numerics mode: two or three of conv,gemm,stock (default conv,gemm)")
    parser.add_argument("--top", type=int, default=25, help="profile mode: ops listed")
    parser.add_argument("--dims", default="", help="U-Net down dims, e.g. 32,64,128 (default: the paper preset's)")
    parser.add_argument("--batch", type=int, default=0, help="default: the paper preset's")
    parser.add_argument("--steps", type=int, default=20)
    parser.add_argument("--warmup", type=int, default=3)
    parser.add_argument("--reps", type=int, default=3)
    parser.add_argument("--threads", type=int, default=1)
    return parser.parse_args(argv)


def main() -> None:
    argv = sys.argv[1:]
    args = parse(argv)
    torch.set_num_threads(args.threads)
    if args.mode == "procs":
        procs_mode(args, argv)
        return
    chunks, _ = make_study_data()
    {"step": step_mode, "profile": profile_mode, "numerics": numerics_mode, "flops": flops_mode,
     "compile": compile_mode, "curves": curves_mode}[args.mode](args, chunks)


if __name__ == "__main__":
    main()
