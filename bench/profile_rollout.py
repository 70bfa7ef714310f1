"""Where a rollout's seconds go: rendering, segmentation, object state (triangulation), IK, physics,
collision checks, interpolation, policy calls, and the rest (Python overhead of the loop, pose
conversions, observation building).

    PYTHONPATH=$PWD MUJOCO_GL=egl OMP_NUM_THREADS=1 .venv/bin/python bench/profile_rollout.py \
        [--rollouts 5 --task push_plate --policy-cache /tmp/small_policy.pt]

Each phase is timed by wrapping its leaf function (no nesting between phases), over the same
`--rollouts` starts of the bench (seed 7), for three drivers: the sequential path (`run_rollout`
per rollout, as `bench.evaluate_policy` runs them), the batched path at the same perception
settings, and the batched path with cheaper rendering (--scale, --samples). The policy is a small
one trained here for a few hundred steps on expert episodes (its success does not matter).
Also prints cProfile's top functions for one sequential rollout with --cprofile.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections import defaultdict
from contextlib import contextmanager
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402
import torch  # noqa: E402

PHASES = ("render", "segmentation", "object_state", "ik", "physics", "collision_check", "interpolation",
          "policy", "success_predicate")


@contextmanager
def phase_timers(task_cls):
    """Patch the leaf functions of each phase with timers; yields the {phase: seconds} dict."""
    import pipeline.runtime.episode as episode
    import pipeline.runtime.executor as executor
    import pipeline.runtime.observer as observer
    from pipeline.learning.policy import DiffusionPolicy
    from pipeline.sim.render import CameraRenderer
    from pipeline.sim.robot_model import PandaKinematics
    from pipeline.sim.scene import SimWorld

    totals: dict[str, float] = defaultdict(float)
    patched = []

    def wrap(owner, name, phase):
        original = getattr(owner, name)

        def timed(*args, **kwargs):
            tic = time.perf_counter()
            try:
                return original(*args, **kwargs)
            finally:
                totals[phase] += time.perf_counter() - tic

        setattr(owner, name, timed)
        patched.append((owner, name, original))

    wrap(CameraRenderer, "rgb", "render")
    wrap(observer, "segment", "segmentation")  # the names Perceiver.step calls
    wrap(observer, "object_state", "object_state")
    wrap(PandaKinematics, "ik", "ik")
    wrap(SimWorld, "step_control", "physics")
    wrap(SimWorld, "robot_table_contact", "collision_check")
    wrap(executor, "interpolate_poses", "interpolation")
    wrap(DiffusionPolicy, "predict_action", "policy")
    wrap(episode, "sample_actions_batched", "policy")
    wrap(task_cls, "success", "success_predicate")
    try:
        yield totals
    finally:
        for owner, name, original in reversed(patched):
            setattr(owner, name, original)


def sequential(policy, task, rig, states, cfg):
    from pipeline.runtime.episode import run_rollout
    from pipeline.runtime.observer import PolicyObserver
    from pipeline.sim.render import CameraRenderer
    from pipeline.sim.scene import SimWorld

    world = SimWorld(task)
    renderer = CameraRenderer(world)
    observer = PolicyObserver(policy, world, renderer, rig, cfg, "lowdim")
    try:
        return [run_rollout(policy, world, renderer, rig, s, rollout=r, seed=r, cfg=cfg, observer=observer)
                for r, s in enumerate(states)]
    finally:
        renderer.close()


def batched(policy, task, rig, states, cfg):
    from pipeline.runtime.episode import run_rollouts_batched

    return run_rollouts_batched(policy, task, rig, states, cfg=cfg)


def profile(driver, policy, task, rig, states, cfg) -> tuple[dict, float, list]:
    with phase_timers(type(task)) as totals:
        tic = time.perf_counter()
        results = driver(policy, task, rig, states, cfg)
        wall = time.perf_counter() - tic
    return dict(totals), wall, results


def print_table(name: str, totals: dict, wall: float, n: int, frames: int) -> None:
    print(f"\n{name}: {n} rollouts, {frames} frames, {wall:.1f} s wall, {wall / n:.2f} s per rollout")
    print(f"  {'phase':<18} {'s/rollout':>9} {'share':>6}")
    rest = wall - sum(totals.get(p, 0.0) for p in PHASES)
    for p in (*PHASES, "other"):
        v = rest if p == "other" else totals.get(p, 0.0)
        print(f"  {p:<18} {v / n:9.3f} {100 * v / wall:5.1f}%")


def setup(args):
    from _small_policy import small_policy
    from pipeline.eval.starts import initial_state
    from pipeline.geometry.rig import rig_from_json
    from pipeline.sim.generate import rig_truth
    from pipeline.sim.robot_model import HOME_Q
    from pipeline.sim.scene import SimWorld
    from pipeline.sim.tasks import get_task

    torch.set_num_threads(int(args.threads))
    tic = time.perf_counter()
    policy = small_policy(args.task, steps=args.train_steps, cache=args.policy_cache)
    print(f"policy: {args.train_steps} training steps, down_dims {policy.cfg.unet.down_dims}, "
          f"{policy.cfg.diffusion.num_inference_steps} DDIM steps ({time.perf_counter() - tic:.0f} s incl. training)")
    task = get_task(args.task)
    world = SimWorld(task)
    world.reset(HOME_Q, 0.08)
    rig = rig_from_json(rig_truth(world, "calib_000"))
    states = [initial_state(args.task, r, 7, task) for r in range(args.rollouts)]
    return policy, task, rig, states


def main() -> None:
    from pipeline.runtime.config import RolloutConfig

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--task", default="push_plate")
    ap.add_argument("--rollouts", type=int, default=5)
    ap.add_argument("--train-steps", type=int, default=300)
    ap.add_argument("--policy-cache", default=None, help="checkpoint path: reuse the small policy across runs")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--scale", type=float, default=0.75, help="render scale of the cheap batched run")
    ap.add_argument("--raw", action=argparse.BooleanOptionalAction, default=True,
                    help="cheap run: segment without the chroma restoration")
    ap.add_argument("--samples", type=int, default=0, help="MSAA samples of the cheap batched run")
    ap.add_argument("--cprofile", action="store_true")
    args = ap.parse_args()
    policy, task, rig, states = setup(args)
    # Warm-up (traced U-Net, segmenter lookup table, GL context) outside the timed runs.
    sequential(policy, task, rig, states[:1], RolloutConfig(timeout_factor=0.2))
    base = RolloutConfig()
    cheap = RolloutConfig(render_scale=args.scale, render_samples=args.samples,
                          restore_chroma=not args.raw)
    runs = [("sequential (run_rollout per rollout, 640x480, MSAA 4)", sequential, base),
            ("batched (same perception)", batched, base),
            (f"batched ({int(640 * args.scale)}x{int(480 * args.scale)}, MSAA {args.samples}, "
             f"{'raw' if args.raw else 'chroma restored'})", batched, cheap)]
    walls = []
    for name, driver, cfg in runs:
        totals, wall, results = profile(driver, policy, task, rig, states, cfg)
        print_table(name, totals, wall, len(states), sum(r.frames for r in results))
        walls.append(wall)
    print(f"\nrollouts/s ratio to sequential: batched {walls[0] / walls[1]:.2f}x, "
          f"batched+cheap rendering {walls[0] / walls[2]:.2f}x")
    if args.cprofile:
        import cProfile
        import pstats

        pr = cProfile.Profile()
        pr.enable()
        sequential(policy, task, rig, states[:1], base)
        pr.disable()
        pstats.Stats(pr).sort_stats("cumulative").print_stats(30)


if __name__ == "__main__":
    main()
