"""Coverage of the seed-level intervals (pipeline/eval/statistics.py) on constructed outcomes with a known seed
variance, and the level of the two seed-aware tests under H0.

Construction (as tests/test_eval_statistics_seeds.py): x_js = 1[mu + tau z_s + omega w_j + e_js > 0] with z, w, e
standard normal: tau the training-seed effect, omega the start effect; the true rate is
Phi(mu / sqrt(1 + tau^2 + omega^2)).

    PYTHONPATH=$PWD OMP_NUM_THREADS=1 .venv/bin/python bench/seed_statistics_coverage.py --reps 200

Prints one row per (seeds, tau): the hierarchical bootstrap's coverage of the true rate and mean half-width, and
the same for the v4 interval (seeds averaged per start, starts resampled); then, at 4 + 4 seeds under H0, how often
seed_permutation_test and mcnemar_all_seeds reject at 0.05.
"""

from __future__ import annotations

import argparse
import math

import numpy as np
from scipy import stats

from pipeline.eval.statistics import (hierarchical_bootstrap_rate, mcnemar_all_seeds, paired_bootstrap_diff,
                                      seed_permutation_test)


def construct(rng, starts, seeds, mu, tau, omega, w=None):
    w = rng.standard_normal(starts) if w is None else w
    z = rng.standard_normal(seeds)
    return (mu + tau * z[None, :] + omega * w[:, None] + rng.standard_normal((starts, seeds)) > 0).astype(float)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--reps", type=int, default=200)
    ap.add_argument("--starts", type=int, default=70)
    ap.add_argument("--boot", type=int, default=1000)
    ap.add_argument("--omega", type=float, default=0.5)
    ap.add_argument("--mu", type=float, default=-0.3)
    args = ap.parse_args(argv)
    print(f"starts {args.starts}, mu {args.mu}, omega {args.omega}, {args.reps} constructions, {args.boot} draws")
    print("| seeds | tau | seed sd of the rate | hierarchical: coverage | half-width | v4 (starts only): coverage |"
          " half-width |")
    print("|---|---|---|---|---|---|---|")
    for seeds in (2, 4, 8):
        for tau in (0.0, 0.25, 0.5):
            rng = np.random.default_rng([seeds, int(100 * tau)])
            truth = float(stats.norm.cdf(args.mu / math.sqrt(1 + tau ** 2 + args.omega ** 2)))
            zs = rng.standard_normal(20000)  # the rate's spread over training seeds
            seed_sd = float(np.std(stats.norm.cdf((args.mu + tau * zs) / math.sqrt(1 + args.omega ** 2))))
            hc, hw, fc, fw = 0, [], 0, []
            for r in range(args.reps):
                x = construct(rng, args.starts, seeds, args.mu, tau, args.omega)
                iv = hierarchical_bootstrap_rate(x, n_boot=args.boot, seed=r)
                hc += iv.lo <= truth <= iv.hi
                hw.append(iv.half_width)
                flat = paired_bootstrap_diff(x, np.zeros(args.starts), n_boot=args.boot, seed=r)
                fc += flat.lo <= truth <= flat.hi
                fw.append(flat.half_width)
            print(f"| {seeds} | {tau} | {100 * seed_sd:.1f} pts | {hc / args.reps:.3f} | {100 * np.mean(hw):.1f} pts"
                  f" | {fc / args.reps:.3f} | {100 * np.mean(fw):.1f} pts |")
    for tau in (0.0, 0.25, 0.5):
        rng = np.random.default_rng([99, int(100 * tau)])
        perm, pair = 0, 0
        for _ in range(args.reps):
            w = rng.standard_normal(args.starts)
            a = construct(rng, args.starts, 4, args.mu, tau, args.omega, w)
            b = construct(rng, args.starts, 4, args.mu, tau, args.omega, w)
            perm += seed_permutation_test(a, b).p_value < 0.05
            pair += mcnemar_all_seeds(a, b).p_value < 0.05
        print(f"H0, 4 + 4 seeds, tau {tau}: seed_permutation_test rejects {perm / args.reps:.3f}, "
              f"mcnemar_all_seeds rejects {pair / args.reps:.3f} (level 0.05)")


if __name__ == "__main__":
    main()
