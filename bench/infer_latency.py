"""Latency of one action chunk (10 DDIM steps, batch 1) through DiffusionPolicy.predict_chunk.

    .venv/bin/python bench/infer_latency.py [--dims 64,128,256 --steps 10 --threads 1]

Same run, same weights: the simple baseline (diffusers DDIMScheduler.step each step and torch's
own small-batch convolutions) against the library's path (precomputed DDIM coefficients, GEMM
convolutions for small batches, U-Net traced and frozen). Prints the median and p90 over --repeats calls.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402
import torch  # noqa: E402

import pipeline.learning.unet as unet  # noqa: E402
from pipeline.learning import DiffusionConfig, DiffusionPolicy, TrainConfig, UNetConfig  # noqa: E402
from pipeline.learning.normalizer import ChunkNormalizer, LimitsNormalizer  # noqa: E402
from pipeline.learning.policy import DenoiserNet  # noqa: E402


def time_calls(fn, repeats: int) -> tuple[float, float]:
    for _ in range(5):
        fn()
    times = []
    for _ in range(repeats):
        tic = time.perf_counter()
        fn()
        times.append(time.perf_counter() - tic)
    return statistics.median(times) * 1e3, float(np.percentile(times, 90)) * 1e3


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--dims", default="64,128,256")
    parser.add_argument("--steps", type=int, default=10)
    parser.add_argument("--repeats", type=int, default=50)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--obs-dim", type=int, default=10)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    cfg = TrainConfig(unet=UNetConfig(down_dims=[int(d) for d in args.dims.split(",")]),
                      diffusion=DiffusionConfig(num_inference_steps=args.steps))
    net = DenoiserNet((args.obs_dim,), 7, cfg)
    normalizer = ChunkNormalizer(LimitsNormalizer.identity(args.obs_dim), LimitsNormalizer.identity(7))
    policy = DiffusionPolicy({"policy": net}, normalizer, cfg, (args.obs_dim,))
    obs = np.random.default_rng(0).normal(size=(2, args.obs_dim)).astype(np.float32)

    saved = unet.SMALL_BATCH_GEMM
    unet.SMALL_BATCH_GEMM = 0  # torch's own conv kernels
    policy.trace = False
    base = time_calls(lambda: policy.predict_chunk(obs, use_scheduler_step=True), args.repeats)
    unet.SMALL_BATCH_GEMM = saved
    untraced = time_calls(lambda: policy.predict_chunk(obs), args.repeats)
    policy.trace = True
    fast = time_calls(lambda: policy.predict_chunk(obs), args.repeats)
    same = np.allclose(policy.predict_chunk(obs, use_scheduler_step=True), policy.predict_chunk(obs), atol=1e-4)
    print(f"dims={cfg.unet.down_dims} ddim_steps={args.steps} batch=1 threads={args.threads}")
    print(f"  baseline (DDIMScheduler.step, torch conv): median {base[0]:6.2f} ms  p90 {base[1]:6.2f} ms")
    print(f"  GEMM conv + DDIM coefficients, eager:     median {untraced[0]:6.2f} ms  p90 {untraced[1]:6.2f} ms")
    print(f"  predict_chunk (+ traced, frozen U-Net):   median {fast[0]:6.2f} ms  p90 {fast[1]:6.2f} ms"
          f"  ({base[0] / fast[0]:.2f}x faster; outputs equal: {same})")


if __name__ == "__main__":
    main()
