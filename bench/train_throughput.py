"""Training samples per second of the Diffusion Policy step (forward, backward, AdamW, clip, EMA).

    .venv/bin/python bench/train_throughput.py --dims 64,128,256 --batch 256

Runs, in one process: a simple baseline (fp32, unfused AdamW, EMA updated parameter by parameter
in Python) and the library's train_policy loop in fp32 and bf16 autocast, on synthetic chunks.
Reports the median step time after warm-up as samples/s and the ratio to the baseline.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import torch  # noqa: E402

from pipeline.learning import TrainConfig, UNetConfig, train_policy  # noqa: E402
from pipeline.learning.experiments import make_study_data  # noqa: E402
from pipeline.learning.noise import make_train_scheduler, noise_chunks  # noqa: E402
from pipeline.learning.normalizer import ChunkNormalizer  # noqa: E402
from pipeline.learning.policy import DenoiserNet  # noqa: E402


def baseline_samples_per_s(chunks, cfg: TrainConfig, steps: int, warmup: int) -> float:
    torch.manual_seed(0)
    norm = ChunkNormalizer.fit(chunks.obs, chunks.actions)
    obs, act = norm.normalize_obs(chunks.obs), norm.action.normalize(chunks.actions)
    net = DenoiserNet(chunks.obs_shape, chunks.action_dim, cfg)
    ema = [p.detach().clone() for p in net.parameters()]
    opt = torch.optim.AdamW(net.parameters(), lr=1e-4, foreach=False)
    sched = make_train_scheduler(cfg.diffusion)
    times = []
    for step in range(warmup + steps):
        tic = time.perf_counter()
        idx = torch.randint(len(chunks), (cfg.batch_size,))
        k = torch.randint(100, (cfg.batch_size,))
        eps = torch.randn(act[idx].shape)
        loss = (net(noise_chunks(sched, act[idx], k, eps), k, obs[idx]) - eps).square().mean()
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(net.parameters(), 1.0)
        opt.step()
        with torch.no_grad():
            for e, p in zip(ema, net.parameters()):
                e.mul_(0.999).add_(p, alpha=0.001)
        times.append(time.perf_counter() - tic)
    return cfg.batch_size / statistics.median(times[warmup:])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--dims", default="64,128,256")
    parser.add_argument("--batch", type=int, default=256)
    parser.add_argument("--steps", type=int, default=15)
    parser.add_argument("--warmup", type=int, default=3)
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    dims = [int(d) for d in args.dims.split(",")]
    chunks, _ = make_study_data()
    cfg = TrainConfig(method="naive", batch_size=args.batch, num_steps=args.warmup + args.steps, progress=False,
                      unet=UNetConfig(down_dims=dims))
    base = baseline_samples_per_s(chunks, cfg, args.steps, args.warmup)
    print(f"dims={dims} batch={args.batch} threads={args.threads} steps={args.steps} (median after {args.warmup})")
    print(f"  baseline (fp32, unfused AdamW, python EMA): {base:8.0f} samples/s")
    for precision in ("fp32", "bf16"):
        cfg.precision = precision
        run = train_policy(chunks, cfg)
        rate = args.batch / statistics.median(run.step_seconds[args.warmup:])
        print(f"  train_policy {precision}:                       {rate:8.0f} samples/s  ({rate / base:.2f}x baseline)")


if __name__ == "__main__":
    main()
