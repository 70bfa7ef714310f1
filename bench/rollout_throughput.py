"""Rollouts per second: the sequential path against batched rollouts, in one run, same policy and starts.

    PYTHONPATH=$PWD MUJOCO_GL=egl OMP_NUM_THREADS=1 .venv/bin/python bench/rollout_throughput.py \
        [--rollouts 100 --sequential-rollouts 20 --scale 0.75 --task push_plate --policy-cache /tmp/p.pt]

Baseline: `run_rollout` once per start with one world, renderer and observer, as
`bench.evaluate_policy` runs a job's rollouts (640x480, MSAA 4, chroma restored). Batched:
`run_rollouts_batched`, first at the baseline's perception settings on the baseline's starts
(outcomes must equal the baseline's, and are checked), then with cheaper perception (--scale,
--samples, --raw: no chroma restoration) on all --rollouts starts. --sequential-rollouts below
--rollouts times the baseline on the first starts only: its cost per rollout does not depend on
how many run (the batched runs' does). Wall and process CPU time are both printed, and both
ratios: on a shared machine CPU time is the steadier of the two.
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
    from pipeline.runtime.config import RolloutConfig

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--task", default="push_plate")
    ap.add_argument("--rollouts", type=int, default=100)
    ap.add_argument("--sequential-rollouts", type=int, default=None, help="default: --rollouts")
    ap.add_argument("--same-perception-rollouts", type=int, default=None,
                    help="batched at the sequential path's perception settings (default: --sequential-rollouts)")
    ap.add_argument("--train-steps", type=int, default=300)
    ap.add_argument("--policy-cache", default=None)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--scale", default="0.75", help="render scales of the cheap batched runs (comma list)")
    ap.add_argument("--raw", action=argparse.BooleanOptionalAction, default=True,
                    help="cheap runs: segment without the chroma restoration")
    ap.add_argument("--samples", type=int, default=0)
    ap.add_argument("--no-cheap", action="store_true", help="skip the cheaper-rendering batched run")
    args = ap.parse_args()
    policy, task, rig, states = setup(args)
    n_seq = min(args.sequential_rollouts or args.rollouts, args.rollouts)
    sequential(policy, task, rig, states[:1], RolloutConfig(timeout_factor=0.2))  # warm-up (trace, LUT, GL)
    base = RolloutConfig()

    def timed(driver, n, cfg):
        wall, cpu = time.perf_counter(), time.process_time()
        out = driver(policy, task, rig, states[:n], cfg)
        return out, time.perf_counter() - wall, time.process_time() - cpu

    def line(name, n, wall, cpu, ref=None):
        text = f"{name:<44} {n:4d} rollouts  wall {wall:7.1f} s ({n / wall:.3f}/s)  cpu {cpu:7.1f} s ({n / cpu:.3f}/s)"
        if ref is not None:
            text += f"  ratio wall {n / wall / (ref[0] / ref[1]):.2f}x, cpu {n / cpu / (ref[0] / ref[2]):.2f}x"
        print(text, flush=True)

    seq, w_seq, c_seq = timed(sequential, n_seq, base)
    ref = (n_seq, w_seq, c_seq)
    line("sequential, 640x480 MSAA 4", n_seq, w_seq, c_seq)
    n_same = min(args.same_perception_rollouts or n_seq, args.rollouts)
    bat, w_bat, c_bat = timed(batched, n_same, base)
    line("batched, 640x480 MSAA 4", n_same, w_bat, c_bat, ref)
    same = all(a.to_dict() == b.to_dict() for a, b in zip(seq, bat))
    print(f"  outcomes equal to sequential on {min(n_seq, n_same)} starts: {same}")
    for scale in ([] if args.no_cheap else [float(v) for v in args.scale.split(",")]):
        cheap = RolloutConfig(render_scale=scale, render_samples=args.samples, restore_chroma=not args.raw)
        fast, w_fast, c_fast = timed(batched, args.rollouts, cheap)
        line(f"batched, {int(640 * scale)}x{int(480 * scale)} MSAA {args.samples}{' raw' if args.raw else ''}",
             args.rollouts, w_fast, c_fast, ref)
        agree = sum(a.success == b.success for a, b in zip(bat, fast))
        print(f"  successes {sum(r.success for r in fast)}/{args.rollouts}; success agrees with full rendering on "
              f"{agree}/{min(n_same, args.rollouts)} shared starts")
    print(f"successes: sequential {sum(r.success for r in seq)}/{n_seq}, batched {sum(r.success for r in bat)}/"
          f"{n_same}; torch threads {torch.get_num_threads()}")
    if not same:
        raise SystemExit("batched outcomes differ from sequential")


if __name__ == "__main__":
    main()
