"""Rollouts per second: the sequential path against batched rollouts, in one run, same policy and starts.

    PYTHONPATH=$PWD MUJOCO_GL=egl OMP_NUM_THREADS=1 .venv/bin/python bench/rollout_throughput.py \
        [--rollouts 100 --sequential-rollouts 100 --task push_plate --policy-cache /tmp/small_policy.pt]

Baseline: `run_rollout` once per start with one world, renderer and observer, as
`bench.evaluate_policy` runs a job's rollouts. Batched: `run_rollouts_batched` on all starts at once,
first at the same perception settings (640x480, MSAA 4: outcomes must equal the baseline's, and
are checked), then with the cheaper rendering (--scale, --samples). --sequential-rollouts below
--rollouts times the baseline on the first starts only (its cost per rollout does not depend on how
many run; the batched runs' does), and compares outcomes on those starts.
The policy is a small one trained for a few hundred steps on expert episodes (bench/_small_policy.py).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import torch  # noqa: E402


def main() -> None:
    from profile_rollout import batched, sequential, setup
    from pipeline.eval.rollout import RolloutConfig

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--task", default="push_plate")
    ap.add_argument("--rollouts", type=int, default=100)
    ap.add_argument("--sequential-rollouts", type=int, default=None, help="default: --rollouts")
    ap.add_argument("--train-steps", type=int, default=300)
    ap.add_argument("--policy-cache", default=None)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--scale", type=float, default=0.75)
    ap.add_argument("--raw", action=argparse.BooleanOptionalAction, default=True,
                    help="cheap run: segment without the chroma restoration")
    ap.add_argument("--samples", type=int, default=0)
    ap.add_argument("--no-cheap", action="store_true", help="skip the cheaper-rendering batched run")
    args = ap.parse_args()
    policy, task, rig, states = setup(args)
    n_seq = min(args.sequential_rollouts or args.rollouts, args.rollouts)
    sequential(policy, task, rig, states[:1], RolloutConfig(timeout_factor=0.2))  # warm-up (trace, LUT, GL)
    base = RolloutConfig()

    tic = time.perf_counter()
    seq = sequential(policy, task, rig, states[:n_seq], base)
    t_seq = time.perf_counter() - tic
    rate_seq = n_seq / t_seq
    print(f"sequential  ({n_seq} rollouts, 640x480 MSAA 4): {t_seq:7.1f} s  {rate_seq:.3f} rollouts/s")

    tic = time.perf_counter()
    bat = batched(policy, task, rig, states, base)
    t_bat = time.perf_counter() - tic
    rate_bat = len(states) / t_bat
    same = all(a.to_dict() == b.to_dict() for a, b in zip(seq, bat[:n_seq]))
    print(f"batched     ({len(states)} rollouts, 640x480 MSAA 4): {t_bat:7.1f} s  {rate_bat:.3f} rollouts/s  "
          f"ratio {rate_bat / rate_seq:.2f}x  outcomes equal to sequential on {n_seq} starts: {same}")
    if not args.no_cheap:
        cheap = RolloutConfig(render_scale=args.scale, render_samples=args.samples,
                          restore_chroma=not args.raw)
        tic = time.perf_counter()
        fast = batched(policy, task, rig, states, cheap)
        t_fast = time.perf_counter() - tic
        rate_fast = len(states) / t_fast
        agree = sum(a.success == b.success for a, b in zip(bat, fast))
        print(f"batched     ({len(states)} rollouts, {int(640 * args.scale)}x{int(480 * args.scale)} MSAA "
              f"{args.samples}{' raw' if args.raw else ''}): {t_fast:7.1f} s  {rate_fast:.3f} rollouts/s  ratio {rate_fast / rate_seq:.2f}x  "
              f"(success agrees with full rendering on {agree}/{len(states)})")
    print(f"successes: sequential {sum(r.success for r in seq)}/{n_seq}, batched {sum(r.success for r in bat)}/"
          f"{len(states)}; torch threads {torch.get_num_threads()}")
    if not same:
        raise SystemExit("batched outcomes differ from sequential")


if __name__ == "__main__":
    main()
