"""Training samples per second of the Diffusion Policy step (forward, backward, AdamW, clip, EMA), as a ratio to a
plain PyTorch loop in the same run. Defaults: the `paper` preset's policy recipe (its dims, batch, lr).

    PYTHONPATH=$PWD .venv/bin/python bench/train_throughput.py --threads 1            # step mode
    ... --batch 256 --threads 2
    ... --mode procs      # 2 processes x 1 thread vs 1 process x 2 threads (aggregate samples/s of train_policy)
    ... --mode flops      # FLOPs per sample; the step's GFLOP/s vs a big matmul's; the convolutions' share
    ... --mode compile    # torch.compile of the forward + loss: compile seconds and samples/s vs eager
    ... --mode curves --steps 500   # loss curves, fp32 vs bf16, same seed (numerics, not speed)

Step mode interleaves, `--reps` times: the plain loop (fp32, stock PyTorch kernels via unet.reference_kernels(),
unfused AdamW, EMA parameter by parameter in Python, per-step uniform draws) and the library's train_policy in
each `--precision`. A rate is batch / median step time after `--warmup` steps; printed: the median over reps,
and the median of the per-rep ratios (the machine is shared, so only same-run ratios mean anything).
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import torch  # noqa: E402

from pipeline.config import load_config  # noqa: E402
from pipeline.learning import TrainConfig, train_policy  # noqa: E402
from pipeline.learning.experiments import make_study_data  # noqa: E402
from pipeline.learning.noise import make_train_scheduler, noise_chunks  # noqa: E402
from pipeline.learning.normalizer import ChunkNormalizer  # noqa: E402
from pipeline.learning.policy import DenoiserNet  # noqa: E402
from pipeline.learning.training import build_stages, lr_at, masked_denoising_loss, train_step  # noqa: E402
from pipeline.learning.unet import reference_kernels  # noqa: E402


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


def step_mode(args, chunks) -> None:
    precisions = args.precision.split(",")
    names = ["plain", *precisions]
    wall: dict[str, list[float]] = {n: [] for n in names}
    cpu: dict[str, list[float]] = {n: [] for n in names}
    for rep in range(args.reps):
        for name in (names if rep % 2 == 0 else names[::-1]):  # ABBA order: drifting load hits both sides
            cfg = make_cfg(args, "fp32" if name == "plain" else name)
            if name == "plain":
                w, c = plain_loop_step_seconds(chunks, cfg)
            else:
                run = train_policy(chunks, cfg)
                w, c = run.step_seconds, run.step_cpu_seconds
            wall[name].append(rate(cfg, w, args.warmup))
            cpu[name].append(rate(cfg, c, args.warmup))
    cfg = make_cfg(args)
    print(f"dims={cfg.unet.down_dims} batch={cfg.batch_size} threads={torch.get_num_threads()} steps={args.steps} "
          f"(median after {args.warmup}) reps={args.reps}; samples/s per wall second | per CPU second")
    for name in names:
        label = "plain loop (fp32, stock kernels, unfused AdamW, python EMA)" if name == "plain" \
            else f"train_policy {name}"
        line = f"  {label:62s} {statistics.median(wall[name]):6.0f} | {statistics.median(cpu[name]):6.0f}"
        if name != "plain":
            rw = [a / b for a, b in zip(wall[name], wall["plain"])]
            rc = [a / b for a, b in zip(cpu[name], cpu["plain"])]
            line += (f"   {statistics.median(rw):.2f}x | {statistics.median(rc):.2f}x plain"
                     f" (per rep {' '.join(f'{r:.2f}' for r in rw)} | {' '.join(f'{r:.2f}' for r in rc)})")
        print(line)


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
    parser.add_argument("--mode", choices=("step", "procs", "flops", "compile", "curves"), default="step")
    parser.add_argument("--dims", default="", help="U-Net down dims, e.g. 32,64,128 (default: the paper preset's)")
    parser.add_argument("--batch", type=int, default=0, help="default: the paper preset's")
    parser.add_argument("--precision", default="fp32,bf16")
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
    {"step": step_mode, "flops": flops_mode, "compile": compile_mode, "curves": curves_mode}[args.mode](args, chunks)


if __name__ == "__main__":
    main()
