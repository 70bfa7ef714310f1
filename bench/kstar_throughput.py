"""Human chunks annotated per second by annotate_kstar (all K steps, --draws noise draws).

    .venv/bin/python bench/kstar_throughput.py [--chunks 10000 --draws 4 --threads 2]

Same run, same classifier (default architecture, untrained: speed does not depend on weights):
the simple baseline loops over k in Python (one forward over all chunks x draws per k, inputs
concatenated) on --baseline-chunks chunks; the library batches k, chunks and draws in one grid.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402
import torch  # noqa: E402

from pipeline.learning import ChunkSet, ClassifierConfig, DiffusionConfig, KStarConfig, annotate_kstar  # noqa: E402
from pipeline.learning.classifier import ClassifierResult, EmbodimentClassifier  # noqa: E402
from pipeline.learning.noise import make_train_scheduler, noise_chunks  # noqa: E402
from pipeline.learning.normalizer import ChunkNormalizer, LimitsNormalizer  # noqa: E402


def fake_chunks(n: int, obs_dim: int, seed: int = 0) -> ChunkSet:
    gen = torch.Generator().manual_seed(seed)
    return ChunkSet(torch.rand((n, 2, obs_dim), generator=gen) * 2 - 1, torch.rand((n, 16, 7), generator=gen) * 2 - 1,
                    torch.zeros(n, dtype=torch.bool), np.array([f"h{i // 50}" for i in range(n)], dtype=object),
                    np.arange(n) % 50)


def per_k_loop(result: ClassifierResult, chunks: ChunkSet, draws: int) -> np.ndarray:
    model, K = result.model, result.diffusion.num_train_timesteps
    sched = make_train_scheduler(result.diffusion)
    clean = chunks.actions.repeat_interleave(draws, 0)
    obs = chunks.obs.repeat_interleave(draws, 0)
    out = np.empty((len(chunks), K), np.float32)
    with torch.inference_mode():
        for k in range(K):
            ks = torch.full((clean.shape[0],), k)
            p = torch.sigmoid(model(ks, noise_chunks(sched, clean, ks, torch.randn(clean.shape)), obs))
            out[:, k] = p.view(-1, draws).mean(1).numpy()
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--chunks", type=int, default=10000)
    parser.add_argument("--baseline-chunks", type=int, default=1000)
    parser.add_argument("--draws", type=int, default=4)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--variant", default="action_only")
    parser.add_argument("--chunks-per-batch", type=int, default=32)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    obs_dim = 10
    cfg = ClassifierConfig(variant=args.variant)
    model = EmbodimentClassifier(16, 7, (obs_dim,), 2, cfg, 100).eval().requires_grad_(False)
    norm = ChunkNormalizer(LimitsNormalizer.identity(obs_dim), LimitsNormalizer.identity(7))
    result = ClassifierResult(model, norm, cfg, DiffusionConfig(), [], [])

    small = fake_chunks(args.baseline_chunks, obs_dim)
    tic = time.perf_counter()
    per_k_loop(result, small, args.draws)
    base_rate = len(small) / (time.perf_counter() - tic)

    chunks = fake_chunks(args.chunks, obs_dim, seed=1)
    tic = time.perf_counter()
    ks = annotate_kstar(result, chunks, KStarConfig(num_draws=args.draws, chunks_per_batch=args.chunks_per_batch))
    elapsed = time.perf_counter() - tic
    rate = len(chunks) / elapsed
    print(f"variant={args.variant} K=100 draws={args.draws} threads={args.threads}")
    print(f"  baseline per-k Python loop ({len(small)} chunks): {base_rate:8.0f} chunks/s")
    print(f"  annotate_kstar ({len(chunks)} chunks):          {rate:8.0f} chunks/s  ({rate / base_rate:.2f}x), "
          f"{elapsed:.1f} s total, curves {ks.curves.shape}")


if __name__ == "__main__":
    main()
