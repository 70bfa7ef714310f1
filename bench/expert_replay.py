"""The zero-training calibration point per task: the expert's logged actions replayed through the rollout executor
(pipeline/eval/expert_replay.py) from the bench's starts. Issue 30: each task must reach >= 95 %.

    PYTHONPATH=$PWD MUJOCO_GL=egl OMP_NUM_THREADS=1 .venv/bin/python bench/expert_replay.py --starts 10 --split dev

One line per task (`<task> replay <k>/<n> expert <k>/<n> (<s> s)`, failed starts with their failure mode), then
`replay_min_rate=<the lowest task's rate>`.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from pipeline.eval.bench import BENCH_SEED, PAPER_TASKS, TEST_SEED
from pipeline.eval.expert_replay import expert_replay
from pipeline.runtime.config import RolloutConfig


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--tasks", default=",".join(PAPER_TASKS))
    parser.add_argument("--starts", type=int, default=10, help="starts 0..n-1 of the split, per task")
    parser.add_argument("--split", choices=("dev", "test"), default="dev")
    parser.add_argument("--timeout-factor", type=float, default=RolloutConfig.timeout_factor)
    parser.add_argument("--gripper-close-above", type=float, default=RolloutConfig.gripper_close_above)
    parser.add_argument("--gripper-open-below", type=float, default=RolloutConfig.gripper_open_below)
    parser.add_argument("--json", type=Path, default=None, help="write every outcome here")
    args = parser.parse_args(argv)
    seed = BENCH_SEED if args.split == "dev" else TEST_SEED
    cfg = RolloutConfig(timeout_factor=args.timeout_factor, gripper_close_above=args.gripper_close_above,
                        gripper_open_below=args.gripper_open_below)
    out = {"split": args.split, "starts_seed": seed, "starts": args.starts, "tasks": {}}
    for task in [t for t in args.tasks.split(",") if t]:
        t0 = time.perf_counter()
        point = expert_replay(task, seed, args.starts, cfg=cfg)
        point["seconds"] = round(time.perf_counter() - t0, 1)
        out["tasks"][task] = point
        fails = [f"r{o['rollout']}:{o['failure_mode']}" for o in point["outcomes"] if not o["success"]]
        print(f"{task} replay {point['successes']}/{point['rollouts']} expert "
              f"{point['expert_successes']}/{point['rollouts']} ({point['seconds']} s)"
              + (f" failed: {' '.join(fails)}" if fails else ""), flush=True)
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(out, indent=1))
    rates = [p["successes"] / max(p["rollouts"], 1) for p in out["tasks"].values()]
    print(f"replay_min_rate={min(rates) if rates else float('nan'):.3f}")
    return out


if __name__ == "__main__":
    main()
