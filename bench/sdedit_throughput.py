"""DemoDiffusion's SDEdit form: its starts rolled out one at a time against all in lockstep, same policy and refs.

    PYTHONPATH=$PWD MUJOCO_GL=egl OMP_NUM_THREADS=1 .venv/bin/python bench/sdedit_throughput.py [--starts 12]

Baseline: `sdedit.run_sdedit_rollout` per start with one world and renderer (how `evaluate_sdedit` ran before
session 7). Batched: `run_rollouts_batched` with `sdedit.sdedit_planner` (what `evaluate_sdedit` runs now). The
human references (one simulated human demo per start, through keypoints -> 3D -> retarget) are made once, outside
both timings, and their time is printed too. Outcomes of the two must be equal and are checked. Wall and process
CPU time are printed with their ratios. The policy is bench/_small_policy.py's (outcomes do not matter here).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def main() -> None:
    import torch

    from _small_policy import small_policy
    from pipeline.eval import sdedit
    from pipeline.eval.bench import BenchConfig
    from pipeline.eval.starts import initial_state
    from pipeline.runtime.config import RolloutConfig
    from pipeline.runtime.observer import make_renderer
    from pipeline.geometry.rig import rig_from_json
    from pipeline.sim.generate import rig_truth
    from pipeline.sim.scene import SimWorld
    from pipeline.sim.tasks import get_task

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--task", default="push_plate")
    ap.add_argument("--starts", type=int, default=12)
    ap.add_argument("--timeout-factor", type=float, default=1.0)
    ap.add_argument("--policy-cache", default=None)
    args = ap.parse_args()
    torch.set_num_threads(1)

    policy = small_policy(args.task, cache=args.policy_cache)
    cfg = BenchConfig(preset="paper", rollouts=args.starts, timeout_factor=args.timeout_factor)
    world = SimWorld(get_task(args.task))
    rig = rig_from_json(rig_truth(world, "calib_000"))
    states = [initial_state(args.task, r, cfg.starts_seed) for r in range(args.starts)]
    s_star = sdedit.s_star_of(policy)
    rcfg = RolloutConfig(timeout_factor=cfg.timeout_factor, image_size=int(cfg.image_size))

    t0 = time.perf_counter()
    refs = {r: sdedit.human_reference(args.task, s, r, cfg.starts_seed, rig, cfg.run_config(), policy.action_columns)
            for r, s in enumerate(states)}
    ref_wall = time.perf_counter() - t0

    def timed(fn):
        wall, cpu = time.perf_counter(), time.process_time()
        out = fn()
        return out, time.perf_counter() - wall, time.process_time() - cpu

    def one_at_a_time():
        renderer = make_renderer(world, rcfg)
        try:
            return [sdedit.run_sdedit_rollout(policy, world, renderer, rig, s, refs[r].actions, rollout=r, seed=r,
                                              s_star=s_star, cfg=rcfg) for r, s in enumerate(states)]
        finally:
            renderer.close()

    sequential, seq_wall, seq_cpu = timed(one_at_a_time)
    batched, bat_wall, bat_cpu = timed(lambda: sdedit.run_rollouts_batched(
        policy, args.task, rig, states, state_kind="lowdim", cfg=rcfg,
        planner=sdedit.sdedit_planner(policy, refs, s_star)))
    same = all(a.to_dict() == b.to_dict() for a, b in zip(sequential, batched))
    frames = sum(r.frames for r in batched)
    print(f"task {args.task}, {args.starts} starts, s* = {s_star}, {frames} simulated frames in all; "
          f"human references {ref_wall:.1f} s (not in the timings below)")
    print(f"  one at a time: wall {seq_wall:7.1f} s  cpu {seq_cpu:7.1f} s")
    print(f"  in lockstep:   wall {bat_wall:7.1f} s  cpu {bat_cpu:7.1f} s")
    print(f"  ratio one-at-a-time / lockstep: wall {seq_wall / bat_wall:.2f}x, cpu {seq_cpu / bat_cpu:.2f}x; "
          f"outcomes equal: {same}")
    if not same:
        sys.exit(1)


if __name__ == "__main__":
    main()
